"""Named tokens on the API: a viewer reads but cannot act (403 naming the role), an
operator acts, a token created or revoked while the daemon runs counts at once, and a
bad token file stops the start without changing anything."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from grainctl.api import create_app
from grainctl.api.auth import MAX_FAILURES, TOKEN_ENV, TOKEN_FILE
from grainctl.errors import GrainctlError
from grainctl.tokens import TOKENS_FILE, TokenFileError, create_token, revoke_token
from tests.grainctl.api.support import AUTH, sim_settings, wait_for

C = {"kind": "collect", "method": None, "max_steps": 50}


def _bearer(secret: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {secret}"}


def test_a_viewer_reads_but_cannot_start_a_trial(client: TestClient, tmp_path: Path) -> None:
    viewer = _bearer(create_token(tmp_path / TOKENS_FILE, "dashboard", "viewer"))
    r = client.post("/api/trials", json=C, headers=viewer)
    assert r.status_code == 403
    assert "'operator'" in r.json()["detail"] and "'dashboard'" in r.json()["detail"]
    assert client.get("/api/status", headers=viewer).json()["state"] == "idle"
    page = client.get("/api/trials", headers=viewer)
    assert page.status_code == 200 and page.json()["total"] == 0  # nothing was started
    for path in ("/api/estop", "/api/reset"):
        assert client.post(path, headers=viewer).status_code == 403
    assert client.get("/api/status").json()["state"] == "idle"


def test_an_operator_token_acts(client: TestClient, tmp_path: Path) -> None:
    path = tmp_path / TOKENS_FILE
    operator = _bearer(create_token(path, "alice", "operator"))
    viewer = _bearer(create_token(path, "screen", "viewer"))
    r = client.post("/api/trials", json=C, headers=operator)
    assert r.status_code == 201, r.text
    trial_id = r.json()["id"]
    wait_for(client, f"/api/trials/{trial_id}", lambda t: t["n_steps"] >= 1)
    assert client.post(f"/api/trials/{trial_id}/abort", headers=viewer).status_code == 403
    r = client.post(f"/api/trials/{trial_id}/abort", headers=operator)
    assert r.status_code == 200 and r.json()["status"] == "aborted"


def test_a_token_revoked_while_the_daemon_runs_gets_401(client: TestClient, tmp_path: Path) -> None:
    path = tmp_path / TOKENS_FILE
    # created after the start: the daemon re-reads the changed file
    secret = create_token(path, "bob", "operator")
    create_token(path, "carol", "operator")
    assert client.post("/api/estop", headers=_bearer(secret)).status_code == 200
    revoke_token(path, "bob")
    r = client.post("/api/reset", headers=_bearer(secret))
    assert r.status_code == 401 and r.json()["detail"] == "missing or wrong bearer token"
    assert client.get("/api/status").json()["state"] == "estopped"  # the reset was refused
    assert client.post("/api/reset", headers=AUTH).status_code == 200  # bootstrap still


def test_refused_viewer_requests_are_not_failed_authentications(
    client: TestClient, tmp_path: Path
) -> None:
    viewer = _bearer(create_token(tmp_path / TOKENS_FILE, "tab", "viewer"))
    for _ in range(MAX_FAILURES + 2):
        assert client.post("/api/estop", headers=viewer).status_code == 403
    # a wrong token is still told 401, not the limiter's 429
    assert client.post("/api/estop", headers=_bearer("wrong")).status_code == 401


def test_a_token_file_broken_while_running_accepts_no_named_token(
    client: TestClient, tmp_path: Path
) -> None:
    path = tmp_path / TOKENS_FILE
    secret = create_token(path, "dave", "operator")
    assert client.post("/api/estop", headers=_bearer(secret)).status_code == 200
    text = path.read_text()
    path.write_text("{not json")
    assert client.post("/api/reset", headers=_bearer(secret)).status_code == 401
    assert client.post("/api/estop", headers=AUTH).status_code == 200
    path.write_text(text)
    os.utime(path, ns=(1, 1))  # a different stamp even on a coarse clock
    assert client.post("/api/reset", headers=_bearer(secret)).status_code == 200


@pytest.mark.parametrize(
    "text",
    [
        "{not json",
        '{"version": 1, "tokens": [{"name": "x", "role": "admin", '
        '"created": "2024-01-01T00:00:00Z", "sha256": "' + "0" * 64 + '"}]}',
        '{"version": 1, "tokens": [], "extra": 1}',
        "",
    ],
)
def test_a_corrupt_token_file_stops_the_start_and_changes_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, text: str
) -> None:
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    path = tmp_path / TOKENS_FILE
    path.write_text(text)
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(TokenFileError, match=f"{TOKENS_FILE}: not a valid token file"):
        create_app(sim_settings(), data_dir=tmp_path, preload_model=False)
    assert path.read_text() == text
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no api_token written
    assert not (tmp_path / TOKEN_FILE).exists()


def test_serve_with_a_corrupt_token_file_exits_with_the_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import uvicorn

    from grainctl.cli import main

    def no_server(self: uvicorn.Server) -> None:
        raise AssertionError("the server started")

    monkeypatch.setattr(uvicorn.Server, "run", no_server)
    monkeypatch.setenv("GRAINCTL_DATA_DIR", str(tmp_path))
    (tmp_path / TOKENS_FILE).write_text("[]")
    assert main(["serve"]) == 2
    err = capsys.readouterr().err
    assert f"grainctl: error: {tmp_path / TOKENS_FILE}: not a valid token file" in err
    assert issubclass(TokenFileError, GrainctlError)
