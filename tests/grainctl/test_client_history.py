"""``grainctl trial list`` with the history's filters and ``grainctl trial export``."""

from __future__ import annotations

import csv
import io
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from bench.api import ServerThread
from grainctl.cli import build_parser, main
from grainctl.store import TrialStore
from tests.grainctl.api.support import live_server


@pytest.fixture
def server(tmp_path: Path) -> Iterator[ServerThread]:
    build_parser()  # the CLI's plugins imported before the rig runs
    with live_server(None, tmp_path / "data") as s:
        yield s


def _store(server: ServerThread) -> TrialStore:
    store = server.server.config.app.state.daemon.store
    assert isinstance(store, TrialStore)
    return store


def test_list_and_export_take_the_filters(
    server: ServerThread, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    store = _store(server)
    a = store.create_trial("manipulate", "grain", task="single").id
    b = store.create_trial("manipulate", "baseline", task="single").id
    store.set_status(a, "aborted", reason="test")
    url = ["--url", server.url]

    assert main(["trial", "list", *url, "--method", "baseline"]) == 0
    out = capsys.readouterr().out
    assert "baseline" in out and "grain " not in out and "(1 of 1 trials)" in out
    assert main(["trial", "list", *url, "--status", "finished"]) == 2
    assert "HTTP 422: query.status: 'finished' is not one of" in capsys.readouterr().err

    dest = tmp_path / "history.csv"
    assert main(["trial", "export", *url, "--out", str(dest), "--status", "aborted"]) == 0
    rows = list(csv.DictReader(io.StringIO(dest.read_text())))
    assert [int(r["id"]) for r in rows] == [a] and rows[0]["reason"] == "test"

    dest = tmp_path / "all.json"
    assert main(["trial", "export", *url, "--format", "json", "--out", str(dest)]) == 0
    assert '"total":2' in dest.read_text()

    dest = tmp_path / "release.zip"
    args = ["trial", "export", *url, "--format", "release", "--out", str(dest)]
    assert main([*args, "--ids", f"{a},{b}"]) == 0
    with zipfile.ZipFile(dest) as zf:  # trials without steps: the header only
        assert zf.read("label/label.csv").decode().splitlines() == [
            "Image Name,Center X,Center Y,Action"
        ]
    capsys.readouterr()
    gone = tmp_path / "missing.zip"
    assert main([*args[:-1], str(gone), "--ids", "99"]) == 2
    assert "HTTP 404" in capsys.readouterr().err
    assert not gone.exists() and not gone.with_name("missing.zip.part").exists()
