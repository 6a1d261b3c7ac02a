"""Provenance: file digests read once per file version, the settings' digest, the code
version with and without a git checkout."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
from pathlib import Path

import pytest

import grainctl
from grainctl.config import parse_settings
from grainctl.provenance import (
    code_version,
    describe_code,
    file_sha256,
    settings_sha256,
    trial_provenance,
)

EXAMPLE_CONFIG = Path(__file__).resolve().parents[2] / "config.toml"  # the defaults, annotated


def sim_settings(**sections: dict[str, object]) -> object:
    return parse_settings(dict(sections))


def test_file_digest_is_sha256_read_once_per_file_version(tmp_path: Path) -> None:
    path = tmp_path / "model.pt"
    path.write_bytes(b"a" * 3_000_000)
    want = hashlib.sha256(b"a" * 3_000_000).hexdigest()
    assert file_sha256(path) == want
    st = path.stat()
    # same size and modification time: the digest is not computed again
    path.write_bytes(b"b" * 3_000_000)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert file_sha256(path) == want
    # a new version of the file: read again
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    assert file_sha256(path) == hashlib.sha256(b"b" * 3_000_000).hexdigest()


def test_settings_digest_follows_settings_but_not_secrets() -> None:
    base = settings_sha256(sim_settings())
    assert base == settings_sha256(sim_settings())
    assert base != settings_sha256(sim_settings(sim={"speedup": 50.0}))
    assert base == settings_sha256(sim_settings(api={"token": "another-secret"}))
    assert len(base) == 64 and int(base, 16) >= 0


def test_code_version_without_a_checkout_or_git(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert describe_code(tmp_path) == grainctl.__version__  # no .git: an installed package
    (tmp_path / ".git").mkdir()
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))  # no git at all
    assert describe_code(tmp_path) == grainctl.__version__


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_code_version_names_the_checkout_commit(tmp_path: Path) -> None:
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@example.org",
           "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@example.org"}  # fmt: skip

    def git(*args: str) -> str:
        out = subprocess.run(
            ["git", "-C", str(tmp_path), *args], env=env, check=True, capture_output=True
        )
        return out.stdout.decode().strip()

    git("init", "-q")
    (tmp_path / "f.txt").write_text("one")
    git("add", "f.txt")
    git("commit", "-qm", "one")
    commit = git("rev-parse", "HEAD")
    assert describe_code(tmp_path) == f"{grainctl.__version__}+g{commit[:12]}"
    (tmp_path / "f.txt").write_text("two")
    assert describe_code(tmp_path) == f"{grainctl.__version__}+g{commit[:12]}.dirty"
    assert code_version() is code_version()  # once per process
    assert code_version().startswith(grainctl.__version__)


def test_trial_provenance_digests_what_was_given(tmp_path: Path) -> None:
    ckpt = tmp_path / "m.pt"
    ckpt.write_bytes(b"weights")
    prov = trial_provenance(sim_settings(), checkpoint=ckpt, config_path=EXAMPLE_CONFIG)
    assert prov["checkpoint"] == "m.pt"
    assert prov["checkpoint_sha256"] == hashlib.sha256(b"weights").hexdigest()
    assert prov["config_sha256"] == hashlib.sha256(EXAMPLE_CONFIG.read_bytes()).hexdigest()
    none = trial_provenance(sim_settings(), checkpoint=tmp_path / "gone.pt")
    assert none["checkpoint"] == "gone.pt" and none["checkpoint_sha256"] is None
    assert none["config_sha256"] is None and none["settings_sha256"] == prov["settings_sha256"]


@pytest.mark.timeout(300)
async def test_evaluate_records_what_ran_each_trial(tmp_path: Path) -> None:
    from grainctl.config import load_settings
    from grainctl.store import TrialStore
    from grainctl.trials.evaluate import EvaluateConfig, evaluate

    cfg = EvaluateConfig(
        tasks=("single",), methods=("grain", "baseline"), trials=1, seed=3, plots=False,
        fast=True, max_steps=1,
    )  # fmt: skip
    settings = load_settings()
    await evaluate(settings, cfg, tmp_path)
    with TrialStore(tmp_path / "store", readonly=True) as store:
        trials = {t.method: t for t in store.list_trials()}
    grain, baseline = trials["grain"], trials["baseline"]
    assert grain.checkpoint == cfg.checkpoint.name
    assert grain.checkpoint_sha256 == hashlib.sha256(cfg.checkpoint.read_bytes()).hexdigest()
    assert baseline.checkpoint is None and baseline.checkpoint_sha256 is None
    for t in (grain, baseline):
        assert t.settings_sha256 == settings_sha256(settings)
        assert t.code_version == code_version()
