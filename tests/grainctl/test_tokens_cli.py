"""``grainctl token create|list|revoke``: the secret printed once and stored hashed (mode
0600), a list without secrets, and refusals that change nothing."""

from __future__ import annotations

import hashlib
import json
import stat
from pathlib import Path

import pytest

from grainctl.cli import main
from grainctl.tokens import TOKENS_FILE, TokenSet, read_tokens


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_create_prints_the_secret_once_and_stores_its_hash(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, out, err = _run(
        capsys, "token", "create", "lab-pc", "--role", "operator", "--data-dir", str(tmp_path)
    )
    assert rc == 0
    secret = out.strip()
    assert "\n" not in secret and len(secret) >= 43  # 32 random bytes
    assert "lab-pc" in err and "operator" in err
    path = tmp_path / TOKENS_FILE
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    text = path.read_text()
    assert secret not in text
    assert hashlib.sha256(secret.encode()).hexdigest() in text
    found = TokenSet(path).match(secret)
    assert found is not None and (found.name, found.role) == ("lab-pc", "operator")
    assert TokenSet(path).match(secret + "x") is None


def test_list_shows_names_roles_and_times_never_a_secret(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = str(tmp_path)
    _, secret_a, _ = _run(capsys, "token", "create", "alice", "--role", "operator", "--data-dir", d)
    _, secret_b, _ = _run(capsys, "token", "create", "screen", "--data-dir", d)
    rc, out, _ = _run(capsys, "token", "list", "--data-dir", d)
    assert rc == 0
    lines = out.splitlines()
    assert lines[0].split() == ["NAME", "ROLE", "CREATED"]
    assert [line.split()[:2] for line in lines[1:]] == [["alice", "operator"], ["screen", "viewer"]]
    digests = [t.sha256 for t in read_tokens(tmp_path / TOKENS_FILE)]
    for hidden in (secret_a.strip(), secret_b.strip(), *digests):
        assert hidden not in out
    rc, out, _ = _run(capsys, "token", "list", "--json", "--data-dir", d)
    rows = json.loads(out)
    assert [sorted(r) for r in rows] == [["created", "name", "role"]] * 2
    assert rows[1]["role"] == "viewer" and rows[1]["created"].endswith("Z")


def test_revoke_removes_the_token(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = str(tmp_path)
    _, secret, _ = _run(capsys, "token", "create", "bob", "--role", "operator", "--data-dir", d)
    _run(capsys, "token", "create", "carol", "--data-dir", d)
    tokens = TokenSet(tmp_path / TOKENS_FILE)
    assert tokens.match(secret.strip()) is not None
    rc, out, _ = _run(capsys, "token", "revoke", "bob", "--data-dir", d)
    assert rc == 0 and "revoked" in out
    assert tokens.match(secret.strip()) is None  # the same set sees the new file
    assert [t.name for t in read_tokens(tmp_path / TOKENS_FILE)] == ["carol"]
    assert stat.S_IMODE((tmp_path / TOKENS_FILE).stat().st_mode) == 0o600


@pytest.mark.parametrize(
    "argv",
    [
        ("token", "revoke", "nobody"),
        ("token", "create", "alice"),  # taken
        ("token", "create", "-bad name"),
        ("token", "create", "x" * 65),
    ],
)
def test_refused_commands_change_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: tuple[str, ...]
) -> None:
    _run(capsys, "token", "create", "alice", "--data-dir", str(tmp_path))
    before = (tmp_path / TOKENS_FILE).read_bytes()
    rc, _, err = _run(capsys, *argv, "--data-dir", str(tmp_path))
    assert rc == 2 and err.startswith("grainctl: error: ")
    assert (tmp_path / TOKENS_FILE).read_bytes() == before


def test_a_corrupt_file_is_named_and_kept(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / TOKENS_FILE
    path.write_text('{"version": 2, "tokens": []}')
    for argv in (("create", "alice"), ("revoke", "alice"), ("list",)):
        rc, out, err = _run(capsys, "token", *argv, "--data-dir", str(tmp_path))
        assert rc == 2 and out == ""
        assert f"{path}: not a valid token file (version" in err
    assert path.read_text() == '{"version": 2, "tokens": []}'


def test_the_data_folder_is_the_daemons(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("GRAINCTL_DATA_DIR", str(tmp_path / "env"))
    assert _run(capsys, "token", "create", "a")[0] == 0
    assert [t.name for t in read_tokens(tmp_path / "env" / TOKENS_FILE)] == ["a"]
    monkeypatch.delenv("GRAINCTL_DATA_DIR")
    config = tmp_path / "lab" / "grainctl.toml"
    config.parent.mkdir()
    config.write_text('[rig]\ndata_dir = "store"\n')
    assert _run(capsys, "token", "create", "b", "--config", str(config))[0] == 0
    assert [t.name for t in read_tokens(tmp_path / "lab" / "store" / TOKENS_FILE)] == ["b"]
