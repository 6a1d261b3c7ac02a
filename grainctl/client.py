"""``grainctl trial ...``: the daemon's HTTP API from the command line (httpx).

- ``grainctl trial start --kind manipulate --task single --method grain --follow``
  starts a trial and, with ``--follow``, prints a line per step as the steps arrive
  (Server-Sent Events) and the outcome at the end; the exit code is 0 for a trial
  completed with success, 1 for any other end. A dropped event stream is resumed with
  ``Last-Event-ID`` (the daemon replays what was missed); when it cannot be, the
  command says so and exits 3 (:data:`EXIT_STREAM_LOST`): the trial may still run.
- ``grainctl trial list``, ``show ID``, ``abort ID``, ``continue ID``.
- ``grainctl trial export --format csv|json|release --out FILE``: the history (one row
  per trial, with the digests of what ran it) or a release-format zip; ``list`` and
  ``export`` take the history's filters (``--since``, ``--until``, ``--status``,
  ``--method``, ``--task``, ``--kind``; ``--ids`` for export).

The daemon is at ``--url`` (default ``$GRAINCTL_URL`` or ``http://127.0.0.1:8000``);
mutating requests carry ``--token`` (default ``$GRAINCTL_API_TOKEN``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from grainctl.errors import GrainctlError

URL_ENV = "GRAINCTL_URL"
TOKEN_ENV = "GRAINCTL_API_TOKEN"
DEFAULT_URL = "http://127.0.0.1:8000"
TERMINAL = ("completed", "aborted", "fault", "estopped", "interrupted")
EXIT_STREAM_LOST = 3  # --follow: the event stream was lost, the trial's end not seen
RECONNECTS = 5  # --follow: tries to resume a dropped event stream, a second apart


class ClientError(GrainctlError):
    """The daemon could not be reached or refused the request; the message says why."""


class ApiClient:
    """A thin client of the daemon's API; a context manager (one connection pool)."""

    def __init__(self, url: str, token: str | None = None, *, timeout_s: float = 30.0) -> None:
        import httpx

        self.url = url.rstrip("/")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(
            base_url=self.url, headers=headers, timeout=httpx.Timeout(timeout_s)
        )

    def __enter__(self) -> ApiClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def request(self, method: str, path: str, **kwargs: Any) -> Any:
        import httpx

        try:
            r = self._http.request(method, path, **kwargs)
        except httpx.TransportError as err:
            raise ClientError(
                f"cannot reach the daemon at {self.url}: {err}; is `grainctl serve` running "
                f"(or set --url / ${URL_ENV})?"
            ) from None
        if r.status_code >= 400:
            raise ClientError(f"{method} {path}: HTTP {r.status_code}: {_detail(r)}")
        return r.json()

    def start(self, body: dict[str, Any]) -> int:
        return int(self.request("POST", "/api/trials", json=body)["id"])

    def list(
        self, limit: int = 20, offset: int = 0, filters: dict[str, str] | None = None
    ) -> dict[str, Any]:
        params = {**(filters or {}), "limit": limit, "offset": offset}
        out: dict[str, Any] = self.request("GET", "/api/trials", params=params)
        return out

    def export(self, fmt: str, out: Path, filters: dict[str, str] | None = None) -> int:
        """Write ``GET /api/trials/export`` to ``out`` (whole or not at all: written
        beside it, then renamed); the bytes written."""
        import httpx

        params = {**(filters or {}), "format": fmt}
        tmp = out.with_name(out.name + ".part")
        size = 0
        try:
            with self._http.stream("GET", "/api/trials/export", params=params) as r:
                if r.status_code >= 400:
                    r.read()
                    raise ClientError(f"GET /api/trials/export: HTTP {r.status_code}: {_detail(r)}")
                with tmp.open("wb") as f:
                    for chunk in r.iter_bytes():
                        f.write(chunk)
                        size += len(chunk)
            os.replace(tmp, out)
        except httpx.TransportError as err:
            raise ClientError(f"cannot reach the daemon at {self.url}: {err}") from None
        except OSError as err:
            raise ClientError(f"cannot write {out}: {err}") from None
        finally:
            tmp.unlink(missing_ok=True)
        return size

    def show(self, trial_id: int) -> dict[str, Any]:
        out: dict[str, Any] = self.request("GET", f"/api/trials/{trial_id}")
        return out

    def abort(self, trial_id: int) -> dict[str, Any]:
        out: dict[str, Any] = self.request("POST", f"/api/trials/{trial_id}/abort")
        return out

    def continue_(self, trial_id: int) -> dict[str, Any]:
        out: dict[str, Any] = self.request("POST", f"/api/trials/{trial_id}/continue")
        return out

    def events(self, last_event_id: int | None = None) -> EventStream:
        """The daemon's event stream, open from now on (events after this are kept);
        ``last_event_id`` resumes a dropped one after that event."""
        return EventStream(self, last_event_id)


def _detail(r: Any) -> str:
    try:
        doc = r.json()
    except ValueError:
        return str(r.text)[:500]
    detail = doc.get("detail", doc) if isinstance(doc, dict) else doc
    if isinstance(detail, list):  # validation errors: name the fields
        parts = []
        for e in detail:
            if isinstance(e, dict):
                loc = ".".join(str(p) for p in e.get("loc", ()) if p != "body")
                parts.append(f"{loc}: {e.get('msg')}" if loc else str(e.get("msg")))
        return "; ".join(parts)
    return str(detail)


class EventStream:
    """``GET /api/events`` as ``(kind, data)`` pairs; a context manager."""

    def __init__(self, client: ApiClient, last_event_id: int | None = None) -> None:
        import httpx

        self._client = client
        self.last_id = last_event_id  # of the last event read (None before one with an id)
        headers = {"Last-Event-ID": str(last_event_id)} if last_event_id is not None else {}
        try:
            self._cm = client._http.stream(
                "GET", "/api/events", headers=headers, timeout=httpx.Timeout(10.0, read=None)
            )
            self._response = self._cm.__enter__()
        except httpx.TransportError as err:
            raise ClientError(f"cannot reach the daemon at {client.url}: {err}") from None
        if self._response.status_code != 200:
            self.close()
            raise ClientError(f"GET /api/events: HTTP {self._response.status_code}")
        self._lines = self._response.iter_lines()

    def __enter__(self) -> EventStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._cm.__exit__(None, None, None)

    def __iter__(self) -> Iterator[tuple[str, Any]]:
        """The events until the stream ends (the daemon stopped, the connection broke:
        either way a dropped stream, to resume with :attr:`last_id`)."""
        import httpx

        kind, data, ident = "message", list[str](), None
        try:
            for line in self._lines:
                if not line:
                    doc = _json("\n".join(data)) if data else None
                    if ident is not None:
                        self.last_id = ident
                    if doc is not None:
                        yield kind, doc
                    kind, data, ident = "message", [], None
                elif line.startswith(":"):
                    continue
                elif line.startswith("event:"):
                    kind = line[6:].strip()
                elif line.startswith("data:"):
                    data.append(line[5:].lstrip())
                elif line.startswith("id:"):
                    with contextlib.suppress(ValueError):
                        ident = int(line[3:].strip())
        except httpx.TransportError:
            return


def _json(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return None


# --- printing ---------------------------------------------------------------------------


def _xy(p: Any) -> str:
    return f"({float(p[0]):.2f}, {float(p[1]):.2f})"


def step_line(ev: dict[str, Any]) -> str:
    """One line for a ``step`` event."""
    tid, idx = ev.get("trial_id"), ev.get("index")
    before = {o["id"]: (o["x_cm"], o["y_cm"]) for o in ev.get("obstacles_before") or ()}
    after = {o["id"]: (o["x_cm"], o["y_cm"]) for o in ev.get("obstacles_after") or ()}
    why = [f"why: {ev['why']}"] if ev.get("why") else []
    if ev.get("action") is None:
        where = ", ".join(f"{i} at {_xy(p)}" for i, p in sorted(before.items())) or "none seen"
        return " | ".join([f"trial {tid} final frame (step {idx}): obstacles {where} cm", *why])
    at = ev.get("action_pos_mm")
    head = f"trial {tid} step {idx}: action {ev['action']}" + (f" at {_xy(at)} mm" if at else "")
    moves = []
    for i in sorted(set(before) | set(after)):
        a, b = before.get(i), after.get(i)
        moves.append(f"obstacle {i} {_xy(a) if a else '?'} -> {_xy(b) if b else 'not seen'} cm")
    pred = ", ".join(f"{p['id']} {_xy((p['x_cm'], p['y_cm']))}" for p in ev.get("predicted") or ())
    return " | ".join([head, *moves] + ([f"predicted {pred} cm"] if pred else []) + why)


def outcome_line(trial: dict[str, Any]) -> str:
    status = trial.get("status")
    reason = trial.get("reason")
    if status == "completed":
        verdict = "success" if trial.get("success") else "no success"
        return f"trial {trial.get('id')} completed: {verdict}" + (f" ({reason})" if reason else "")
    return f"trial {trial.get('id')} {status}" + (f": {reason}" if reason else "")


def exit_code(trial: dict[str, Any]) -> int:
    return 0 if trial.get("status") == "completed" and trial.get("success") else 1


def follow(
    client: ApiClient,
    events: EventStream,
    trial_id: int,
    out: IO[str],
    *,
    reconnects: int = RECONNECTS,
    wait_s: float = 1.0,
    err: IO[str] | None = None,
) -> int:
    """Print the trial's steps and status changes until it ends; its exit code. A
    dropped stream is resumed from its last event (``reconnects`` tries, ``wait_s``
    apart); when it cannot be, :data:`EXIT_STREAM_LOST`, and no outcome is printed for a
    trial whose end was not seen."""
    err = err if err is not None else sys.stderr
    state: dict[str, Any] = {"last": None}
    stream: EventStream | None = events
    tries = 0
    while True:
        if stream is not None:
            ended = _print_events(stream, trial_id, out, state)
            if stream is not events:
                stream.close()
            if ended:
                break
            last_id = stream.last_id
        trial = _show_quietly(client, trial_id)  # it may have ended while unseen
        if trial is not None and trial.get("status") in TERMINAL:
            print(outcome_line(trial), file=out, flush=True)
            return exit_code(trial)
        if tries >= reconnects:
            now = trial.get("status") if trial is not None else "unknown"
            print(
                f"grainctl: the event stream was lost and could not be resumed; trial "
                f"{trial_id} has not ended (last seen {now}): see `grainctl trial show "
                f"{trial_id}`",
                file=err,
                flush=True,
            )
            return EXIT_STREAM_LOST
        tries += 1
        print(f"trial {trial_id}: event stream lost; resuming it", file=err, flush=True)
        time.sleep(wait_s)
        try:
            stream = client.events(last_id)
        except ClientError:
            stream = None
    trial = client.show(trial_id)
    print(outcome_line(trial), file=out, flush=True)
    return exit_code(trial)


def _show_quietly(client: ApiClient, trial_id: int) -> dict[str, Any] | None:
    try:
        return client.show(trial_id)
    except ClientError:
        return None


def _print_events(events: EventStream, trial_id: int, out: IO[str], state: dict[str, Any]) -> bool:
    """Print the stream's events of the trial; True once it has ended, False when the
    stream ended first."""
    for kind, ev in events:
        if not isinstance(ev, dict):
            continue
        if kind == "step" and ev.get("trial_id") == trial_id:
            print(step_line(ev), file=out, flush=True)
        elif kind == "trial" and ev.get("id") == trial_id:
            status = ev.get("status")
            if status in TERMINAL:
                return True
            if status != state["last"]:
                state["last"] = status
                hint = ""
                if status == "awaiting_reset":
                    hint = f": reset the tank, then run `grainctl trial continue {trial_id}`"
                print(f"trial {trial_id}: {status}{hint}", file=out, flush=True)
        elif kind == "fault":
            print(f"fault: {ev.get('device')}: {ev.get('reason')}", file=out, flush=True)
        elif kind == "lost":
            print(f"trial {trial_id}: some events were missed", file=out, flush=True)
    return False


# --- the commands --------------------------------------------------------------------------


def _target(text: str) -> dict[str, Any]:
    """``[ID:]X,Y`` (cm) -> ``{id, x_cm, y_cm}``."""
    ident: int | None = None
    if ":" in text:
        head, text = text.split(":", 1)
        try:
            ident = int(head)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected [ID:]X,Y, got {head!r}:...") from None
    try:
        x, y = (float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected [ID:]X,Y in cm, got {text!r}") from None
    return {"id": ident, "x_cm": x, "y_cm": y}


def _client(args: argparse.Namespace) -> ApiClient:
    logging.getLogger("httpx").setLevel(logging.WARNING)  # a line per request otherwise
    token = args.token if args.token is not None else os.environ.get(TOKEN_ENV)
    return ApiClient(args.url, token or None)


def body_of(args: argparse.Namespace) -> dict[str, Any]:
    # kind and method always named (a collection's omitted --method draws its group);
    # a manipulation without --task or --method is refused by the daemon, naming the field
    body: dict[str, Any] = {"kind": args.kind, "method": args.method}
    for name in ("task", "max_steps", "seed", "k"):
        value = getattr(args, name)
        if value is not None:
            body[name] = value
    if args.target:
        body["targets"] = args.target
    if args.obstacle:
        body["obstacles"] = [{k: v for k, v in o.items() if v is not None} for o in args.obstacle]
    if args.obstacle_kind is not None:
        body["obstacle"] = args.obstacle_kind
    if args.confirm_reset:
        body["confirm_reset"] = True
    return body


def _cmd_start(args: argparse.Namespace) -> int:
    body = body_of(args)
    with _client(args) as client:
        events = client.events() if args.follow else None
        try:
            trial_id = client.start(body)
            if args.json and not args.follow:
                print(json.dumps({"id": trial_id}))
            else:
                print(f"trial {trial_id} started", flush=True)
            if events is None:
                return 0
            return follow(client, events, trial_id, sys.stdout)
        finally:
            if events is not None:
                events.close()


_FILTERS = ("since", "until", "status", "method", "task", "kind", "ids")


def filters_of(args: argparse.Namespace) -> dict[str, str]:
    """The history's query parameters given on the command line."""
    return {n: str(getattr(args, n)) for n in _FILTERS if getattr(args, n, None) is not None}


def _cmd_list(args: argparse.Namespace) -> int:
    with _client(args) as client:
        page = client.list(args.limit, args.offset, filters_of(args))
    if args.json:
        print(json.dumps(page, indent=2))
        return 0
    for t in page["trials"]:
        ok = {True: "success", False: "no success", None: ""}[t.get("success")]
        print(
            f"{t['id']:>5}  {t['kind']:<10} {t['method']:<14} {t.get('task') or '-':<12} "
            f"{t['status']:<14} {ok:<10} steps {t['n_steps']}"
        )
    shown = len(page["trials"])
    print(f"({page['offset'] + shown} of {page['total']} trials)")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    with _client(args) as client:
        size = client.export(args.format, args.out, filters_of(args))
    print(f"{args.out}: {size} bytes ({args.format})")
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    with _client(args) as client:
        trial = client.show(args.id)
    if args.json:
        print(json.dumps(trial, indent=2))
        return 0
    print(
        f"trial {trial['id']}: {trial['kind']} {trial['method']}"
        + (f" task {trial['task']}" if trial.get("task") else "")
        + f", seed {trial.get('seed')}"
    )
    for s in trial.get("steps", ()):
        print("  " + step_line({**s, "trial_id": trial["id"]}))
    print(outcome_line(trial))
    return 0


def _cmd_abort(args: argparse.Namespace) -> int:
    with _client(args) as client:
        trial = client.abort(args.id)
    print(outcome_line(trial))
    return 0


def _cmd_continue(args: argparse.Namespace) -> int:
    with _client(args) as client:
        client.continue_(args.id)
    print(f"trial {args.id}: reset confirmed, continuing")
    return 0


def add_connection_options(q: argparse.ArgumentParser) -> None:
    """The daemon's URL, the token and ``--json`` (every client command)."""
    q.add_argument(
        "--url",
        default=os.environ.get(URL_ENV, DEFAULT_URL),
        help=f"the daemon (default ${URL_ENV} or {DEFAULT_URL})",
    )
    q.add_argument("--token", default=None, help=f"API token (default ${TOKEN_ENV})")
    q.add_argument("--json", action="store_true", help="print the API's JSON")


def add_placement_options(q: argparse.ArgumentParser) -> None:
    """A trial request's K, targets, placed obstacles and reset confirmation (shared by
    ``grainctl trial start`` and ``grainctl queue``)."""
    q.add_argument("--k", type=int, default=None, help="manipulate: obstacles (K)")
    q.add_argument(
        "--target",
        type=_target,
        action="append",
        metavar="[ID:]X,Y",
        help="a target in cm (repeat; ID groups p then q of one obstacle)",
    )
    q.add_argument(
        "--obstacle",
        type=_target,
        action="append",
        metavar="X,Y",
        help="simulated rig: place an obstacle here, cm (repeat)",
    )
    q.add_argument(
        "--obstacle-kind", default=None, help="simulated rig: the placed obstacles' kind"
    )
    q.add_argument(
        "--confirm-reset", action="store_true", help="collect: wait for `trial continue` first"
    )


def register(subparsers: Any) -> None:
    """Add ``trial`` (start, list, show, abort, continue) to the ``grainctl`` parser."""
    p = subparsers.add_parser("trial", help="start, follow and manage trials on a running daemon")
    sub = p.add_subparsers(dest="trial_command", required=True)

    q = sub.add_parser(
        "start",
        help="start a trial",
        description="Start a trial. With --follow: exit 0 for a trial completed with "
        f"success, 1 for any other end, {EXIT_STREAM_LOST} when the event stream was lost "
        "and could not be resumed (the trial may still run), 2 for a refused request.",
    )
    add_connection_options(q)
    q.add_argument("--kind", choices=("manipulate", "collect"), required=True)
    q.add_argument("--task", default=None, help="manipulate (required): single, sequential, ...")
    q.add_argument(
        "--method",
        default=None,
        help="manipulate (required): the policy (grain, baseline, ...); collect: the plan "
        "group (omitted: drawn as the paper's proportions)",
    )
    q.add_argument("--max-steps", dest="max_steps", type=int, default=None)
    q.add_argument("--seed", type=int, default=None)
    add_placement_options(q)
    q.add_argument("--follow", action="store_true", help="print the steps until the trial ends")
    q.set_defaults(func=_cmd_start)

    def filters(q: argparse.ArgumentParser, ids: bool) -> None:
        when = "Unix seconds or ISO 8601 (2026-12-18T04:00:00Z; no offset: UTC)"
        q.add_argument("--since", default=None, help=f"created at or after: {when}")
        q.add_argument("--until", default=None, help=f"created before: {when}")
        for name in ("status", "method", "task", "kind"):
            q.add_argument(f"--{name}", default=None, help="a comma list")
        if ids:
            q.add_argument("--ids", default=None, help="a comma list of trial ids")

    q = sub.add_parser("list", help="the trial history, newest first")
    add_connection_options(q)
    q.add_argument("--limit", type=int, default=20)
    q.add_argument("--offset", type=int, default=0)
    filters(q, ids=False)
    q.set_defaults(func=_cmd_list)

    q = sub.add_parser(
        "export",
        help="export the history: csv, json, or a release-format zip",
        description="Export the trials the filters select, by id: csv (one row per trial "
        "with the model checkpoint's, settings' and config file's SHA-256 and the code "
        "version), json, or release (a zip of the release's folder format, at most 100 "
        "trials).",
    )
    add_connection_options(q)
    q.add_argument("--format", choices=("csv", "json", "release"), default="csv")
    q.add_argument("--out", type=Path, required=True, help="the file to write")
    filters(q, ids=True)
    q.set_defaults(func=_cmd_export)

    for name, func, text in (
        ("show", _cmd_show, "one trial with its steps"),
        ("abort", _cmd_abort, "abort the trial under way"),
        ("continue", _cmd_continue, "confirm the tank's reset: the trial goes on"),
    ):
        q = sub.add_parser(name, help=text)
        add_connection_options(q)
        q.add_argument("id", type=int)
        q.set_defaults(func=func)
