"""The interpreter's settings for device control, set and undone by one component."""

from __future__ import annotations

import gc
import sys

import pytest

from grainctl.runtime import InterpreterTuning


def test_the_outermost_tuning_sets_and_undoes_the_switch_interval_and_the_freeze() -> None:
    # the test session runs inside one already (tests/conftest.py): leave it, then nest
    outer_interval = sys.getswitchinterval()
    with InterpreterTuning(0.002) as inner:
        assert sys.getswitchinterval() == outer_interval  # the outermost's setting stays
        with pytest.raises(RuntimeError, match="reentrant"):
            inner.__enter__()
    assert sys.getswitchinterval() == outer_interval
    assert gc.get_freeze_count() > 0  # the session's freeze is not undone by the inner one


def test_a_bad_switch_interval_is_refused() -> None:
    with pytest.raises(ValueError, match="switch_interval_s"):
        InterpreterTuning(0.0)


def test_freeze_now_belongs_inside_its_block() -> None:
    with pytest.raises(RuntimeError, match="outside"):
        InterpreterTuning().freeze_now()


def test_in_a_fresh_process_it_is_undone_on_exit() -> None:
    import subprocess
    from pathlib import Path

    code = (
        "import gc, sys\n"
        "from grainctl.runtime import InterpreterTuning\n"
        "before = sys.getswitchinterval()\n"
        "with InterpreterTuning() as t:\n"
        "    assert sys.getswitchinterval() == 0.001 and gc.get_freeze_count() > 0\n"
        "    t.freeze_now()\n"
        "assert sys.getswitchinterval() == before and gc.get_freeze_count() == 0\n"
    )
    root = Path(__file__).resolve().parents[2]
    subprocess.run([sys.executable, "-c", code], cwd=root, check=True, timeout=60)
