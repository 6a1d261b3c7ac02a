"""Named API tokens: ``grainctl token create|list|revoke``, kept hashed in the data folder.

Each token has a name and a role: ``viewer`` (reads) or ``operator`` (every action:
trials, e-stop, reset). Only the SHA-256 of a token's secret (32 random bytes) is
stored, in ``<data dir>/tokens.json`` (mode 0600, replaced atomically), so a copy of
the file lets nobody in. The secret is printed once, by ``create``. A running daemon
sees a token created or revoked at its next check (the file is re-read when it
changes). ``$GRAINCTL_API_TOKEN``, the config's ``api.token`` or the ``api_token``
file stay the bootstrap operator, which no command here can revoke."""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import hmac
import json
import logging
import os
import re
import secrets
import sys
import tempfile
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal, cast, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from grainctl.errors import GrainctlError

logger = logging.getLogger(__name__)

TOKENS_FILE = "tokens.json"
Role = Literal["viewer", "operator"]
ROLES: tuple[str, ...] = get_args(Role)
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
SECRET_BYTES = 32
_VERSION = 1


class TokenError(GrainctlError):
    """A token command that cannot be done (an unknown name, a name taken)."""


class TokenFileError(GrainctlError):
    """The token file cannot be read or is not a token file; nothing was changed."""


class _Entry(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field(pattern=NAME_RE.pattern)
    role: Role
    created: datetime
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")


class _File(BaseModel):
    model_config = ConfigDict(extra="forbid")
    version: Literal[1]
    tokens: list[_Entry]


@dataclass(frozen=True)
class NamedToken:
    name: str
    role: Role
    created: datetime
    sha256: str

    def public(self) -> dict[str, str]:
        """What ``list`` shows: never the hash."""
        return {"name": self.name, "role": self.role, "created": _iso(self.created)}


def digest(secret: str) -> str:
    return hashlib.sha256(secret.encode("utf-8")).hexdigest()


def _iso(t: datetime) -> str:
    return t.astimezone(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def read_tokens(path: Path) -> tuple[NamedToken, ...]:
    """The tokens in ``path`` (none when it does not exist); :class:`TokenFileError`
    saying what is wrong with a file that is not a token file."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return ()
    except (OSError, UnicodeDecodeError) as err:
        raise TokenFileError(f"{path}: cannot read the token file: {err}") from None
    try:
        doc = _File.model_validate_json(text)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "(top level)"
        raise TokenFileError(
            f"{path}: not a valid token file ({where}: {first['msg']}); fix it, or move it "
            "away to start without named tokens"
        ) from None
    names = [e.name for e in doc.tokens]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise TokenFileError(f"{path}: not a valid token file (names twice: {', '.join(dupes)})")
    return tuple(NamedToken(e.name, e.role, e.created, e.sha256) for e in doc.tokens)


def _write_tokens(path: Path, tokens: tuple[NamedToken, ...]) -> None:
    """Replace ``path`` atomically: a daemon reading it sees the old file or the new."""
    doc = {
        "version": _VERSION,
        "tokens": [
            {"name": t.name, "role": t.role, "created": _iso(t.created), "sha256": t.sha256}
            for t in tokens
        ],
    }
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:  # mkstemp's mode is 0600
            json.dump(doc, f, indent=2)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """Two commands at once would otherwise each write the file without the other's token."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path.parent / f".{path.name}.lock", os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def create_token(path: Path, name: str, role: str) -> str:
    """Add a token; returns its secret, which is stored nowhere."""
    if not NAME_RE.fullmatch(name):
        raise TokenError(
            f"token name {name!r}: 1-64 letters, digits, '.', '_' or '-', not starting with "
            "a punctuation mark"
        )
    if role not in ROLES:
        raise TokenError(f"role {role!r}: one of {', '.join(ROLES)}")
    with _locked(path):
        tokens = read_tokens(path)
        if any(t.name == name for t in tokens):
            raise TokenError(f"a token named {name!r} exists: revoke it first")
        secret = secrets.token_urlsafe(SECRET_BYTES)
        now = datetime.now(UTC).replace(microsecond=0)
        new = NamedToken(name, cast(Role, role), now, digest(secret))
        _write_tokens(path, (*tokens, new))
    return secret


def revoke_token(path: Path, name: str) -> None:
    with _locked(path):
        tokens = read_tokens(path)
        kept = tuple(t for t in tokens if t.name != name)
        if len(kept) == len(tokens):
            raise TokenError(f"no token named {name!r}")
        _write_tokens(path, kept)


class TokenSet:
    """The daemon's view of the token file: :meth:`match` re-reads the file when its
    stat (mtime, size, inode) changed since the last read, so a check costs one ``stat``.
    The file written by the commands above always gets a new inode. A file that turns
    invalid while the daemon runs accepts no named token (a revocation must not be lost
    to a bad edit) until it is valid again. Thread-safe."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._lock = threading.Lock()
        # stat before the read: a change in between is then seen at the next check
        self._stamp = self._stat()
        self._tokens: tuple[NamedToken, ...] = read_tokens(path)  # raises at start

    def _stat(self) -> tuple[int, int, int] | None:
        try:
            st = self.path.stat()
        except FileNotFoundError:
            return None
        return (st.st_mtime_ns, st.st_size, st.st_ino)

    def tokens(self) -> tuple[NamedToken, ...]:
        with self._lock:
            stamp = self._stat()
            if stamp != self._stamp:
                try:
                    self._tokens = read_tokens(self.path)
                except TokenFileError as err:
                    logger.error("%s; named tokens refused until it is fixed", err)
                    self._tokens = ()
                self._stamp = stamp
            return self._tokens

    def match(self, secret: str) -> NamedToken | None:
        """The token whose secret this is; every stored hash is compared, in constant time."""
        given = digest(secret).encode()
        found: NamedToken | None = None
        for t in self.tokens():
            if hmac.compare_digest(given, t.sha256.encode()):
                found = t
        return found


def tokens_path(args: argparse.Namespace) -> Path:
    """``--data-dir``, else the config's data directory (relative to the config's folder),
    as ``grainctl serve`` finds it."""
    if args.data_dir is not None:
        return Path(args.data_dir) / TOKENS_FILE
    from grainctl.config import config_base, load_settings

    settings = load_settings(args.config)
    base = config_base(args.config)
    return settings.data_dir(base) / TOKENS_FILE


def _cmd_create(args: argparse.Namespace) -> int:
    path = tokens_path(args)
    secret = create_token(path, args.name, args.role)
    if args.json:
        print(json.dumps({"name": args.name, "role": args.role, "token": secret}))
    else:
        print(secret)
        print(
            f"grainctl: token {args.name!r} ({args.role}) added to {path}; it is shown only "
            "now: send it as 'Authorization: Bearer <token>'",
            file=sys.stderr,
        )
    return 0


def _cmd_list(args: argparse.Namespace) -> int:
    rows = [t.public() for t in read_tokens(tokens_path(args))]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    if not rows:
        print("no named tokens")
        return 0
    width = max(4, *(len(r["name"]) for r in rows))
    print(f"{'NAME':<{width}}  {'ROLE':<8}  CREATED")
    for r in rows:
        print(f"{r['name']:<{width}}  {r['role']:<8}  {r['created']}")
    return 0


def _cmd_revoke(args: argparse.Namespace) -> int:
    path = tokens_path(args)
    revoke_token(path, args.name)
    print(f"grainctl: token {args.name!r} revoked")
    return 0


def register(subparsers: Any) -> None:
    """Add ``token`` (create, list, revoke) to the ``grainctl`` parser."""
    p = subparsers.add_parser("token", help="named API tokens (viewer or operator)")
    sub = p.add_subparsers(dest="token_command", required=True)

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument(
            "--config", type=Path, default=None, help="TOML config (default: the built-in defaults)"
        )
        q.add_argument(
            "--data-dir",
            dest="data_dir",
            type=Path,
            default=None,
            help="the daemon's data folder (default: the config's, or $GRAINCTL_DATA_DIR)",
        )

    q = sub.add_parser("create", help="add a token and print its secret (once)")
    common(q)
    q.add_argument("name")
    q.add_argument(
        "--role",
        choices=ROLES,
        default="viewer",
        help="viewer reads, operator acts (default viewer)",
    )
    q.add_argument("--json", action="store_true", help="print {name, role, token}")
    q.set_defaults(func=_cmd_create)

    q = sub.add_parser("list", help="names, roles and creation times (never a secret)")
    common(q)
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=_cmd_list)

    q = sub.add_parser("revoke", help="remove a token; the daemon refuses it from then on")
    common(q)
    q.add_argument("name")
    q.set_defaults(func=_cmd_revoke)
