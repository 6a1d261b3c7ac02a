"""The trial history: filters on GET /api/trials, the exports, what each trial records."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import threading
import zipfile
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

import grainctl
from grainctl.api import create_app
from grainctl.history import CSV_FIELDS
from grainctl.predictors import DEFAULT_CHECKPOINTS
from grainctl.provenance import settings_sha256
from grainctl.store import TrialStore
from tests.grainctl.api.support import AUTH, TOKEN, sim_settings, wait_trial_end

ROOT = Path(__file__).resolve().parents[3]

M = {"kind": "manipulate", "task": "single", "max_steps": 1, "seed": 2}


def _run(client: TestClient, method: str) -> dict[str, Any]:
    r = client.post("/api/trials", json={**M, "method": method}, headers=AUTH)
    assert r.status_code == 201, r.text
    trial = wait_trial_end(client, r.json()["id"], timeout=60.0)
    assert trial["status"] == "completed", trial
    return trial


def _store(client: TestClient) -> TrialStore:
    store = client.app.state.daemon.store  # type: ignore[attr-defined]
    assert store is not None
    return store


def test_csv_export_has_a_row_per_trial_with_the_digests(client: TestClient) -> None:
    grain = _run(client, "grain")
    baseline = _run(client, "baseline")
    shipped = DEFAULT_CHECKPOINTS["sim"]["image"]
    want = hashlib.sha256(shipped.read_bytes()).hexdigest()
    settings = client.app.state.daemon.settings  # type: ignore[attr-defined]

    r = client.get("/api/trials/export?format=csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert "attachment" in r.headers["content-disposition"]
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert tuple(rows[0]) == CSV_FIELDS
    assert [int(row["id"]) for row in rows] == [grain["id"], baseline["id"]]
    g, b = rows
    assert g["method"] == "grain" and g["checkpoint"] == shipped.name
    assert g["checkpoint_sha256"] == want
    assert b["method"] == "baseline" and b["checkpoint"] == b["checkpoint_sha256"] == ""
    for row in rows:
        assert row["settings_sha256"] == settings_sha256(settings)
        assert row["config_sha256"] == ""  # the app was given settings, no file
        assert row["code_version"].startswith(grainctl.__version__)
        assert row["status"] == "completed" and row["success"] in ("true", "false")
        assert row["excavations"] == "1" and row["steps"] == "2"
        assert float(row["final_error_cm"]) >= 0.0
        assert row["created_at"].endswith("Z") and row["ended_at"] >= row["created_at"]

    # the same digests in the trial, the list and the JSON export
    shown = client.get(f"/api/trials/{grain['id']}").json()
    assert shown["checkpoint_sha256"] == want and shown["code_version"] == g["code_version"]
    listed = client.get("/api/trials").json()["trials"]
    assert [t["checkpoint_sha256"] for t in listed] == [None, want]
    doc = client.get("/api/trials/export?format=json&method=grain").json()
    assert doc["total"] == 1 and doc["trials"][0]["checkpoint_sha256"] == want
    assert doc["filters"]["method"] == ["grain"]


def test_release_export_is_a_zip_of_the_release_format(
    client: TestClient, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    temp = tmp_path / "temp"
    temp.mkdir()
    monkeypatch.setattr("tempfile.tempdir", str(temp))
    trial = _run(client, "baseline")
    other = _store(client).create_trial("collect", "same_start").id  # no steps
    r = client.get(f"/api/trials/export?format=release&ids={trial['id']}")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/zip"
    with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
        names = set(zf.namelist())
        labels = list(csv.reader(io.StringIO(zf.read("label/label.csv").decode())))
        rows = list(csv.DictReader(io.StringIO(zf.read("trials.csv").decode())))
        report = json.loads(zf.read("export.json"))
    stem = f"grainctl_{trial['id']}_0"
    assert labels[0] == ["Image Name", "Center X", "Center Y", "Action"]
    assert [row[0] for row in labels[1:]] == [f"{stem}.png"]
    assert {f"train_images(RawD)/{stem}.png", f"train_images(D)/{stem}.png",
            f"train_images(Action)/{stem}_action.png"} <= names  # fmt: skip
    assert [int(row["id"]) for row in rows] == [trial["id"]]
    assert report["rows"] == 1 and report["trials"] == [f"grainctl_{trial['id']}"]
    assert r.headers["content-length"] == str(len(r.content))
    assert list(temp.iterdir()) == []  # the export's folder is gone once it is sent

    r = client.get("/api/trials/export?format=release&ids=999")
    assert r.status_code == 404 and "999" in r.json()["detail"]
    monkeypatch.setattr("grainctl.history.MAX_RELEASE_TRIALS", 1)
    r = client.get(f"/api/trials/export?format=release&ids={trial['id']},{other}")
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "ids"]


def test_list_filters_select_and_count(client: TestClient) -> None:
    store = _store(client)
    a = store.create_trial("manipulate", "grain", task="single").id
    b = store.create_trial("manipulate", "baseline", task="sequential").id
    c = store.create_trial("collect", "same_start").id
    store.set_status(a, "completed", success=True)
    store.set_status(b, "aborted", reason="test")

    def ids(query: str) -> list[int]:
        r = client.get(f"/api/trials?{query}")
        assert r.status_code == 200, r.text
        page = r.json()
        assert page["total"] == len(page["trials"])
        return [t["id"] for t in page["trials"]]

    assert ids("") == [c, b, a]
    assert ids("status=completed,aborted") == [b, a]
    assert ids("method=baseline") == [b]  # a page cached per filter
    assert ids("method=grain") == [a]
    assert ids("task=sequential&kind=manipulate") == [b]
    assert ids("kind=collect") == [c]
    created = store.get_trial(b).created_at
    assert ids(f"since={created}") == [c, b]
    assert ids("since=2999-01-01T00:00:00Z") == []
    assert ids("until=1970-01-02") == []
    rows = list(csv.DictReader(io.StringIO(client.get("/api/trials/export?kind=collect").text)))
    assert [int(r["id"]) for r in rows] == [c]


# (query, the parameter the 422 names)
BAD_QUERIES = [
    ("since=yesterday", "since"),
    ("until=1e999", "until"),
    ("status=finished", "status"),
    ("kind=dig", "kind"),
    ("ids=1,x", "ids"),
    ("since=2026-02-01&until=2026-01-01", "until"),
]


def test_bad_filters_answer_422_naming_the_parameter(client: TestClient) -> None:
    _store(client).create_trial("collect", "same_start")
    for query, field in BAD_QUERIES:
        for path in ("/api/trials", "/api/trials/export"):
            r = client.get(f"{path}?{query}")
            assert r.status_code == 422, (path, query, r.text)
            assert r.json()["detail"][0]["loc"] == ["query", field], query
    r = client.get("/api/trials/export?format=xml")
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "format"]
    assert client.get("/api/trials").json()["total"] == 1


def test_a_config_file_given_is_recorded_by_digest(tmp_path: Path) -> None:
    config = tmp_path / "rig.toml"
    config.write_text((ROOT / "config.toml").read_text() + "\n# this rig\n")
    app = create_app(
        sim_settings(), token=TOKEN, data_dir=tmp_path, preload_model=False, config_path=config
    )
    with TestClient(app) as client:
        trial = _run(client, "baseline")
    assert trial["config_sha256"] == hashlib.sha256(config.read_bytes()).hexdigest()
    assert trial["checkpoint"] is None and trial["checkpoint_sha256"] is None


def test_one_release_export_at_a_time(client: TestClient, monkeypatch: pytest.MonkeyPatch) -> None:
    import grainctl.history as history

    entered, release = threading.Event(), threading.Event()
    real = history.release_zip

    def held(*args: Any, **kwargs: Any) -> Any:
        entered.set()
        assert release.wait(30.0)
        return real(*args, **kwargs)

    monkeypatch.setattr(history, "release_zip", held)
    first: list[Any] = []
    worker = threading.Thread(
        target=lambda: first.append(client.get("/api/trials/export?format=release"))
    )
    worker.start()
    try:
        assert entered.wait(30.0)
        r = client.get("/api/trials/export?format=release")
        assert r.status_code == 409 and "under way" in r.json()["detail"]
        assert client.get("/api/trials/export?format=csv").status_code == 200
    finally:
        release.set()
        worker.join(30.0)
    assert first[0].status_code == 200
    assert client.get("/api/trials/export?format=release").status_code == 200
