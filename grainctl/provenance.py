"""What ran a trial: the model checkpoint's digest, the settings' and config file's
digests and the code version, as the trial store keeps them (``PROVENANCE_COLS``).

Digests are SHA-256, hex. A file's digest is computed once per content as the file
system reports it (path, size, modification time), so a trial never re-reads a
checkpoint it has read before. The code version is ``grainctl.__version__``, with
``+g<commit>`` (and ``.dirty`` for uncommitted changes to tracked files) when the
package runs from a git checkout and git answers; it is computed once per process.
Everything here reads files or runs git: call it off the event loop.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import subprocess
import threading
from pathlib import Path
from typing import Any

import grainctl

logger = logging.getLogger(__name__)

_CHUNK = 1 << 20  # bytes read at a time
_GIT_TIMEOUT_S = 5.0
# settings that are secrets: left out of the settings' digest (a new token is no new setup)
_SECRETS = (("api", "token"), ("notify", "secret"))

_digests: dict[tuple[str, int, int], str] = {}
_digests_lock = threading.Lock()


def file_sha256(path: Path | str) -> str:
    """The file's SHA-256 (hex), read once per (path, size, mtime)."""
    p = Path(path).resolve()
    st = p.stat()
    key = (str(p), st.st_size, st.st_mtime_ns)
    with _digests_lock:
        known = _digests.get(key)
    if known is not None:
        return known
    h = hashlib.sha256()
    with p.open("rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    digest = h.hexdigest()
    with _digests_lock:
        _digests[key] = digest
    return digest


def settings_sha256(settings: Any) -> str:
    """SHA-256 of the resolved settings as canonical JSON (sorted keys, compact),
    secrets left out."""
    doc = settings.model_dump(mode="json")
    for section, key in _SECRETS:
        if isinstance(doc.get(section), dict):
            doc[section].pop(key, None)
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _git(root: Path, *args: str) -> str | None:
    try:
        out = subprocess.run(
            ["git", "-C", str(root), *args],
            capture_output=True,
            text=True,
            errors="replace",
            timeout=_GIT_TIMEOUT_S,
            check=True,
            env={**os.environ, "GIT_OPTIONAL_LOCKS": "0"},
        )
    except (OSError, ValueError, subprocess.SubprocessError) as err:
        logger.debug("git %s: %s", " ".join(args), err)
        return None
    return out.stdout.strip()


def describe_code(root: Path) -> str:
    """``__version__``, with the commit of the checkout at ``root`` when there is one."""
    version = grainctl.__version__
    if not (root / ".git").exists():  # an installed package: no checkout of its own
        return version
    commit = _git(root, "rev-parse", "--verify", "HEAD")
    if not commit:
        return version
    dirty = _git(root, "status", "--porcelain", "--untracked-files=no")
    return f"{version}+g{commit[:12]}" + (".dirty" if dirty else "")


@functools.cache
def code_version() -> str:
    """This process's code version (computed once)."""
    return describe_code(Path(grainctl.__file__).resolve().parent.parent)


def trial_provenance(
    settings: Any, *, checkpoint: Path | str | None = None, config_path: Path | str | None = None
) -> dict[str, str | None]:
    """The provenance of a trial run with ``settings``, the model ``checkpoint`` (None:
    the method has no model) and the config file ``config_path`` (None: none given). A
    file that cannot be read gets no digest (logged); nothing here stops a trial."""

    def digest(path: Path | str | None) -> str | None:
        if path is None:
            return None
        try:
            return file_sha256(path)
        except OSError as err:
            logger.warning("cannot digest %s: %s", path, err)
            return None

    return {
        "checkpoint": None if checkpoint is None else Path(checkpoint).name,
        "checkpoint_sha256": digest(checkpoint),
        "settings_sha256": settings_sha256(settings),
        "config_sha256": digest(config_path),
        "code_version": code_version(),
    }
