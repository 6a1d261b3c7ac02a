"""``grainctl queue ...``: the daemon's trial queue from the command line.

- ``grainctl queue add --kind manipulate --task single --method grain --seed 1`` queues
  one trial (the options of ``grainctl trial start``);
- ``grainctl queue batch --kind manipulate --methods grain,baseline --tasks single
  --seeds 1-5 --repeats 2 --max-steps 10`` queues every method x task x seed, each
  ``--repeats`` times;
- ``grainctl queue list``, ``rm ID``, ``move ID POSITION`` (0: next), ``pause``,
  ``resume``.

``--url`` and ``--token`` as for ``grainctl trial`` (:mod:`grainctl.client`).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from grainctl.client import (
    _client,
    add_connection_options,
    add_placement_options,
    body_of,
)


def _seeds(text: str) -> list[int]:
    """``1,2,5-8`` -> ``[1, 2, 5, 6, 7, 8]``."""
    out: list[int] = []
    try:
        for part in text.split(","):
            lo, sep, hi = part.strip().partition("-")
            out.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seeds like 1,2,5-8, got {text!r}") from None
    return out


def _names(text: str) -> list[str]:
    return [p.strip() for p in text.split(",") if p.strip()]


def entry_line(e: dict[str, Any]) -> str:
    """One queue entry: id, status, what it runs, its trial."""
    req = e.get("request", {})
    what = " ".join(
        str(v)
        for v in (req.get("kind"), req.get("method") or "plan", req.get("task"))
        if v is not None
    )
    seed = f" seed {req['seed']}" if req.get("seed") is not None else ""
    trial = f"  trial {e['trial_id']}" if e.get("trial_id") is not None else ""
    reason = f"  ({e['reason']})" if e.get("reason") and e["status"] != "completed" else ""
    return f"{e['id']:>5}  {e['status']:<12} {what}{seed}{trial}{reason}"


def _print_queue(q: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(q, indent=2))
        return
    print(f"queue {q['state']}" + (f": {q['reason']}" if q.get("reason") else ""))
    for e in q.get("entries", ()):
        print(entry_line(e))
    if q.get("done"):
        print("done (newest first):")
        for e in q["done"]:
            print(entry_line(e))


def _added(r: dict[str, Any], as_json: bool) -> int:
    if as_json:
        print(json.dumps(r, indent=2))
    else:
        ids = [e["id"] for e in r["entries"]]
        shown = f"{ids[0]}" if len(ids) == 1 else f"{ids[0]}-{ids[-1]}"
        print(f"queued {len(ids)} trial{'s' * (len(ids) != 1)} (entry {shown}); queue {r['state']}")
    return 0


def _cmd_add(args: argparse.Namespace) -> int:
    with _client(args) as client:
        r = client.request("POST", "/api/queue", json={"trials": [body_of(args)]})
    return _added(r, args.json)


def _cmd_batch(args: argparse.Namespace) -> int:
    batch: dict[str, Any] = {"kind": args.kind, "seeds": args.seeds, "repeats": args.repeats}
    # a collection's omitted --methods draws its plan group
    batch["methods"] = args.methods if args.methods else [None]
    if args.tasks:
        batch["tasks"] = args.tasks
    for name in ("max_steps", "k"):
        if getattr(args, name) is not None:
            batch[name] = getattr(args, name)
    if args.target:
        batch["targets"] = args.target
    if args.obstacle:
        batch["obstacles"] = [{k: v for k, v in o.items() if v is not None} for o in args.obstacle]
    if args.obstacle_kind is not None:
        batch["obstacle"] = args.obstacle_kind
    if args.confirm_reset:
        batch["confirm_reset"] = True
    with _client(args) as client:
        r = client.request("POST", "/api/queue", json={"batch": batch})
    return _added(r, args.json)


def _cmd_list(args: argparse.Namespace) -> int:
    with _client(args) as client:
        q = client.request("GET", "/api/queue", params={"done": args.done})
    _print_queue(q, args.json)
    return 0


def _cmd_rm(args: argparse.Namespace) -> int:
    with _client(args) as client:
        e = client.request("DELETE", f"/api/queue/{args.id}")
    print(json.dumps(e, indent=2) if args.json else f"entry {e['id']} removed")
    return 0


def _cmd_move(args: argparse.Namespace) -> int:
    with _client(args) as client:
        q = client.request("POST", f"/api/queue/{args.id}/move", json={"position": args.position})
    _print_queue(q, args.json)
    return 0


def _cmd_pause(args: argparse.Namespace) -> int:
    with _client(args) as client:
        q = client.request("POST", f"/api/queue/{args.queue_command}")
    print(json.dumps(q, indent=2) if args.json else f"queue {q['state']}")
    return 0


def _trial_options(q: argparse.ArgumentParser) -> None:
    """What a trial shares with ``grainctl trial start`` (a batch's lists aside)."""
    q.add_argument("--kind", choices=("manipulate", "collect"), required=True)
    q.add_argument("--max-steps", dest="max_steps", type=int, default=None)
    add_placement_options(q)


def register(subparsers: Any) -> None:
    """Add ``queue`` (add, batch, list, rm, move, pause, resume) to the parser."""
    p = subparsers.add_parser("queue", help="the trial queue of a running daemon")
    sub = p.add_subparsers(dest="queue_command", required=True)

    q = sub.add_parser("add", help="queue one trial")
    add_connection_options(q)
    _trial_options(q)
    q.add_argument("--task", default=None, help="manipulate (required): single, sequential, ...")
    q.add_argument("--method", default=None, help="the policy, or a collection's plan group")
    q.add_argument("--seed", type=int, default=None)
    q.set_defaults(func=_cmd_add)

    q = sub.add_parser("batch", help="queue every method x task x seed, --repeats times each")
    add_connection_options(q)
    _trial_options(q)
    q.add_argument(
        "--methods", type=_names, default=None, help="comma-separated (collect: plan groups)"
    )
    q.add_argument("--tasks", type=_names, default=None, help="comma-separated (manipulate)")
    q.add_argument("--seeds", type=_seeds, required=True, help="e.g. 1,2,5-8")
    q.add_argument("--repeats", type=int, default=1)
    q.set_defaults(func=_cmd_batch)

    q = sub.add_parser("list", help="the running and pending entries, then finished ones")
    add_connection_options(q)
    q.add_argument("--done", type=int, default=10, help="finished entries shown (newest)")
    q.set_defaults(func=_cmd_list)

    q = sub.add_parser("rm", help="remove a pending entry")
    add_connection_options(q)
    q.add_argument("id", type=int)
    q.set_defaults(func=_cmd_rm)

    q = sub.add_parser("move", help="move a pending entry (position 0: the next to run)")
    add_connection_options(q)
    q.add_argument("id", type=int)
    q.add_argument("position", type=int)
    q.set_defaults(func=_cmd_move)

    for name, text in (
        ("pause", "start no further entry until resume"),
        ("resume", "go on"),
    ):
        q = sub.add_parser(name, help=text)
        add_connection_options(q)
        q.set_defaults(func=_cmd_pause)
