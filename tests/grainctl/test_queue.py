"""The trial queue's parts without a rig: batches, the list's rules, its file, and what
a restart makes of entries a dead process left running."""

from __future__ import annotations

import json
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from grainctl.daemon import Daemon
from grainctl.errors import Conflict, NotFound
from grainctl.queue import QUEUE_FILE, QueueFileError, QueueRunner, TrialQueue
from grainctl.queue_bodies import MAX_ENTRIES, EntryInvalid, check_batch, expand_batch
from grainctl.store import TrialStore
from tests.grainctl.api.support import sim_settings
from tests.grainctl.test_notify import SECRET, Receiver, verified

TASKS = ("single", "sequential", "multi", "unseen")
M = {"kind": "manipulate", "task": "single", "method": "baseline"}


def test_a_batch_is_every_method_task_and_seed_repeated() -> None:
    batch = {"kind": "manipulate", "methods": ["grain", "baseline"], "tasks": ["single"],
             "seeds": [1, 2], "repeats": 2, "max_steps": 5}  # fmt: skip
    bodies = expand_batch(batch)
    assert [(b["method"], b["seed"]) for b in bodies] == [
        ("grain", 1), ("grain", 1), ("grain", 2), ("grain", 2),
        ("baseline", 1), ("baseline", 1), ("baseline", 2), ("baseline", 2),
    ]  # fmt: skip
    assert all(b == {**M, "method": b["method"], "seed": b["seed"], "max_steps": 5}
               for b in bodies)  # fmt: skip
    collect = expand_batch({"kind": "collect", "methods": [None], "seeds": [3]})
    assert collect == [{"kind": "collect", "method": None, "seed": 3}]  # no task named


def test_a_batch_over_the_limit_or_with_a_bad_field_is_refused() -> None:
    big = {"kind": "collect", "methods": [None], "seeds": list(range(MAX_ENTRIES + 1))}
    with pytest.raises(EntryInvalid, match="at most 1000") as err:
        expand_batch(big)
    assert err.value.loc == ("batch",)
    with pytest.raises(EntryInvalid) as err:
        check_batch({"kind": "manipulate", "methods": ["baseline"], "tasks": ["quadruped"],
                     "seeds": [1]}, TASKS)  # fmt: skip
    assert err.value.loc == ("batch", "tasks") and "cannot run on this rig" in str(err.value)
    with pytest.raises(EntryInvalid) as err:
        check_batch({"kind": "collect", "methods": [None], "seeds": [1], "max_steps": 0}, TASKS)
    assert err.value.loc == ("batch", "max_steps")


def test_remove_and_move_only_pending_entries(tmp_path: Path) -> None:
    q = TrialQueue(tmp_path / QUEUE_FILE)
    a, b, c = q.add([{**M, "seed": s} for s in (1, 2, 3)])
    a.status = "running"
    with pytest.raises(Conflict, match="abort the trial"):
        q.remove(a.id)
    with pytest.raises(Conflict, match="only pending"):
        q.move(a.id, 0)
    q.move(c.id, 0)
    assert [e.id for e in q.entries] == [a.id, c.id, b.id]  # the running one stays first
    with pytest.raises(EntryInvalid, match="within 0-1"):
        q.move(b.id, 2)
    q.finish(a, "completed", None)
    with pytest.raises(Conflict, match="has ended"):
        q.remove(a.id)
    assert q.remove(b.id) is b
    with pytest.raises(NotFound):
        q.remove(b.id)
    assert [e.id for e in q.entries] == [c.id] and [e.id for e in q.done] == [a.id]


def test_the_file_round_trips_and_a_corrupt_one_is_named(tmp_path: Path) -> None:
    path = tmp_path / QUEUE_FILE
    q = TrialQueue(path)
    q.add([M, {"kind": "collect", "method": None}])
    q.paused, q.pause_reason = True, "why"
    q.finish(q.entries[0], "refused", "task: no")
    q.write(q.to_doc())
    again = TrialQueue.load(path)
    assert again.to_doc() == q.to_doc()
    assert [p.name for p in tmp_path.iterdir()] == [QUEUE_FILE]  # no temp file left
    path.write_text("{not json")
    with pytest.raises(QueueFileError, match=str(path)):
        TrialQueue.load(path)
    path.write_text(json.dumps({"version": 99}))
    with pytest.raises(QueueFileError, match="format version 99"):
        TrialQueue.load(path)


def _left_running(tmp_path: Path, entries: list[dict[str, Any]]) -> QueueRunner:
    """A queue file with ``entries`` as a dead daemon left it; the store reopened (its
    unfinished trials now interrupted)."""
    doc = {"version": 1, "next_id": len(entries) + 1, "paused": False, "pause_reason": "",
           "entries": entries, "done": []}  # fmt: skip
    (tmp_path / QUEUE_FILE).write_text(json.dumps(doc))
    store = TrialStore(tmp_path)
    runner = QueueRunner(SimpleNamespace(data_dir=tmp_path, store=store))  # type: ignore[arg-type]
    runner.queue = TrialQueue.load(tmp_path / QUEUE_FILE)
    return runner


def _entry(ident: int, status: str, trial_id: int | None, started_at: float | None) -> Any:
    return {"id": ident, "request": M, "status": status, "trial_id": trial_id, "reason": None,
            "queued_at": 1.0, "started_at": started_at, "ended_at": None}  # fmt: skip


def test_a_restart_ends_entries_left_running_and_keeps_the_pending(tmp_path: Path) -> None:
    with TrialStore(tmp_path) as store:
        done = store.create_trial("manipulate", "baseline", task="single").id
        store.set_status(done, "completed", success=False)
        before = time.time() - 1.0
        killed = store.create_trial("manipulate", "baseline", task="single").id
    runner = _left_running(
        tmp_path,
        [_entry(1, "running", killed, before), _entry(2, "pending", None, None)],
    )
    try:
        assert runner._recover()
        (entry,) = runner.queue.done
        assert (entry.id, entry.status, entry.trial_id) == (1, "interrupted", killed)
        assert [(e.id, e.status) for e in runner.queue.entries] == [(2, "pending")]
    finally:
        runner.daemon.store.close()  # type: ignore[union-attr]


def test_an_entry_whose_trial_id_was_not_saved_finds_it_or_is_interrupted(
    tmp_path: Path,
) -> None:
    started = time.time() - 1.0
    with TrialStore(tmp_path) as store:
        killed = store.create_trial("manipulate", "baseline", task="single").id
    runner = _left_running(
        tmp_path, [_entry(1, "running", None, started), _entry(2, "running", None, time.time())]
    )
    try:
        runner._recover()
        first, second = runner.queue.done
        assert (first.status, first.trial_id) == ("interrupted", killed)
        # started after every trial stored: it never began; never run a second time
        assert (second.status, second.trial_id) == ("interrupted", None)
        assert "before the trial was recorded" in str(second.reason)
        assert runner.queue.entries == []
    finally:
        runner.daemon.store.close()  # type: ignore[union-attr]


async def test_the_queue_run_to_its_end_sends_queue_finished(tmp_path: Path) -> None:
    async with Receiver() as rx:
        notify = {"urls": [rx.url], "secret": SECRET, "events": ["queue.finished"]}
        d = Daemon(sim_settings(notify=notify), data_dir=tmp_path, preload_model=False)
        await d.start()
        try:
            assert d.queue is not None
            added = await d.queue.add([{**M, "max_steps": 1, "seed": s} for s in (1, 2)])
            (got,) = await rx.wait(1, "queue.finished")
        finally:
            await d.shutdown()
    done = verified(got)["data"]["done"]
    assert [e["id"] for e in done] == [e.id for e in added]
    assert [e["status"] for e in done] == ["completed", "completed"]
    assert all(isinstance(e["trial_id"], int) for e in done)


async def test_a_corrupt_queue_file_stops_the_start_before_the_devices_open(
    tmp_path: Path,
) -> None:
    (tmp_path / QUEUE_FILE).write_text('{"version": 1, "entries": [')
    d = Daemon(sim_settings(), data_dir=tmp_path, preload_model=False)
    try:
        with pytest.raises(QueueFileError, match="fix or move it away"):
            await d.start()
        assert d.rig is None
    finally:
        await d.shutdown()
    assert (tmp_path / QUEUE_FILE).read_text() == '{"version": 1, "entries": ['  # kept
