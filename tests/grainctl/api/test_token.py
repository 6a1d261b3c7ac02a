"""The API token: the environment's, the config's, or one generated once and kept in the
data folder (mode 0600)."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from grainctl.api import create_app
from grainctl.api.auth import TOKEN_ENV, TOKEN_FILE
from tests.grainctl.api.support import sim_settings


def _app_token(data: Path, **api: str) -> str:
    app = create_app(sim_settings(api=api), data_dir=data, preload_model=False)
    token: str = app.state.api_token
    return token


def test_a_generated_token_is_kept_in_the_data_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    first = _app_token(tmp_path)
    path = tmp_path / TOKEN_FILE
    assert path.read_text().strip() == first and len(first) >= 32
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert _app_token(tmp_path) == first  # a restart keeps it
    app = create_app(sim_settings(), data_dir=tmp_path, preload_model=False)
    with TestClient(app) as c:
        headers = {"Authorization": f"Bearer {first}"}
        assert c.post("/api/estop", headers=headers).status_code == 200
    printed = capsys.readouterr().out
    assert f"API token stored in {path}" in printed and first not in printed


def test_the_environment_or_the_config_token_writes_no_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(TOKEN_ENV, "from-the-environment")
    assert _app_token(tmp_path, token="from-the-config") == "from-the-environment"
    monkeypatch.delenv(TOKEN_ENV)
    assert _app_token(tmp_path, token="from-the-config") == "from-the-config"
    assert not (tmp_path / TOKEN_FILE).exists()
