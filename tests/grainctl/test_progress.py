"""The one progress bar: rewritten in place on a terminal, plain lines off it."""

from __future__ import annotations

import io

from grainctl.progress import ProgressBar, bar, hms


def test_the_bar_and_the_time() -> None:
    assert bar(1, 4, 8) == "[##......]" and bar(9, 4, 4) == "[####]" and bar(0, 0, 2) == "[##]"
    assert hms(65) == "1m05s" and hms(3 * 3600 + 120) == "3h02m"


def test_off_a_terminal_a_line_every_every_s_and_the_last_one_at_close() -> None:
    out = io.StringIO()
    p = ProgressBar(stream=out, tty=False, every_s=3600.0)
    p.show("a")
    p.show("b")  # within every_s of "a": not written yet
    p.close()
    assert out.getvalue() == "a\nb\n"
    quiet = io.StringIO()
    q = ProgressBar(stream=quiet, tty=False, every_s=None)
    q.show("never")
    q.print("epoch 1 done")
    q.close()
    assert quiet.getvalue() == "epoch 1 done\n"


def test_on_a_terminal_the_line_is_rewritten_and_ended() -> None:
    out = io.StringIO()
    p = ProgressBar(stream=out, tty=True, tty_every_s=0.0)
    p.show("one")
    p.show("two")
    p.print("kept")
    p.show("three")
    p.close()
    text = out.getvalue()
    assert text == "\rone\x1b[K\rtwo\x1b[K\rkept\x1b[K\n\rthree\x1b[K\n"
