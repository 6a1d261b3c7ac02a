"""Trial store: life cycle, durability across reopen, recovery, faults, integrity, threads."""

from __future__ import annotations

import errno
import json
import os
import sqlite3
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from grainctl.errors import GrainctlError
from grainctl.store import (
    SCHEMA_VERSION,
    IllegalTransition,
    ObstaclePos,
    StoreError,
    StoreFull,
    StoreLocked,
    StoreReadOnly,
    TrialNotFound,
    TrialStatus,
    TrialStore,
)
from grainctl.store.frames import FileOps

Depth = Callable[[int], np.ndarray]


def _step(store: TrialStore, trial_id: int, depth: np.ndarray, i: int = 0, **kw: object):
    args: dict[str, object] = {
        "action_index": i % 15,
        "action_pos_mm": (100.0 + i, 50.0),
        "obstacles_before": [ObstaclePos(0, 20.0 + i, 18.0)],
        "obstacles_after": [{"id": 0, "x_cm": 20.5 + i, "y_cm": 19.0}],
        "predictions": {"candidates": [[float(a), 18.0 + a / 10] for a in range(15)]},
        "started_at": 1000.0 + i,
        "ended_at": 1003.0 + i,
    }
    args.update(kw)
    return store.add_step(trial_id, depth, **args)  # type: ignore[arg-type]


def test_trial_is_visible_as_running_before_any_step(store: TrialStore) -> None:
    trial = store.create_trial("manipulate", "greedy", task="single", seed=7, targets=[[30, 25]])
    # Another connection (as the API uses) sees the committed trial at once.
    with TrialStore(store.root, readonly=True) as other:
        seen = other.get_trial(trial.id)
    assert seen.status is TrialStatus.RUNNING
    assert seen.n_steps == 0
    assert seen.started_at is not None and seen.ended_at is None
    assert (seen.method, seen.task, seen.seed, seen.targets) == ("greedy", "single", 7, [[30, 25]])
    raw = sqlite3.connect(store.db_path)
    try:
        assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert raw.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        assert raw.execute("SELECT status FROM trials").fetchall() == [("running",)]
    finally:
        raw.close()


def test_steps_are_readable_after_reopen(store_root: Path, depth_frame: Depth) -> None:
    frames = [depth_frame(i) for i in range(3)]
    with TrialStore(store_root) as s:
        trial = s.create_trial("collect", "random", config={"locations": [2]}, seed=1)
        written = [
            _step(s, trial.id, f, i, ground_truth={"obstacles": [[0, 20.0, 18.0]]})
            for i, f in enumerate(frames)
        ]
        s.set_status(trial.id, "completed", success=True, reason="10 excavations")
    with TrialStore(store_root) as s:
        back = s.steps(trial.id)
        assert back == written
        assert [b.index for b in back] == [0, 1, 2]
        assert back[1].obstacles_after == (ObstaclePos(0, 21.5, 19.0),)
        assert back[2].action_pos_mm == (102.0, 50.0)
        assert back[0].predictions["candidates"][3] == [3.0, 18.3]
        assert back[0].ground_truth == {"obstacles": [[0, 20.0, 18.0]]}
        for step, frame in zip(back, frames, strict=True):
            assert np.array_equal(s.load_frame(step), frame)
        t = s.get_trial(trial.id)
        assert (t.status, t.success, t.reason, t.n_steps) == (
            "completed",
            True,
            "10 excavations",
            3,
        )
        assert s.recovered == ()
        doc = json.loads(json.dumps({"trial": t.to_json(), "step": back[1].to_json()}))
        assert doc["trial"]["status"] == "completed"
        assert doc["step"]["obstacles_after"] == [{"id": 0, "x_cm": 21.5, "y_cm": 19.0}]


def test_newer_schema_is_refused(store_root: Path) -> None:
    TrialStore(store_root).close()
    raw = sqlite3.connect(store_root / "trials.sqlite")
    raw.execute(f"PRAGMA user_version={SCHEMA_VERSION + 1}")
    raw.commit()
    raw.close()
    with pytest.raises(StoreError, match="schema version"):
        TrialStore(store_root)
    with pytest.raises(StoreError, match="schema version"):
        TrialStore(store_root, readonly=True)
    with pytest.raises(StoreError, match="no trial store"):
        TrialStore(store_root / "absent", readonly=True)


def test_leftovers_become_interrupted_on_open(store_root: Path, depth_frame: Depth) -> None:
    with TrialStore(store_root) as s:
        running = s.create_trial("collect", "random").id
        _step(s, running, depth_frame(0))
        pending = s.create_trial("collect", "random", status="pending").id
        waiting = s.create_trial("collect", "random").id
        s.set_status(waiting, "awaiting_reset")
        done = s.create_trial("manipulate", "greedy").id
        s.set_status(done, "completed", success=False, reason="no action helps")
        aborted = s.create_trial("manipulate", "greedy").id
        s.set_status(aborted, "aborted", reason="operator")
    with TrialStore(store_root) as s:
        assert s.recovered == (running, pending, waiting)
        for tid in (running, pending, waiting):
            t = s.get_trial(tid)
            assert t.status is TrialStatus.INTERRUPTED
            assert t.success is None and t.ended_at is not None
            assert t.reason and "interrupted" in t.reason
        assert s.get_trial(running).n_steps == 1
        assert s.get_trial(done).status == "completed" and s.get_trial(done).success is False
        assert s.get_trial(aborted).reason == "operator"
    with TrialStore(store_root) as s:
        assert s.recovered == ()


@pytest.mark.parametrize("terminal", ["completed", "aborted", "fault", "estopped", "interrupted"])
def test_terminal_trials_never_change(store: TrialStore, terminal: str, depth_frame: Depth) -> None:
    tid = store.create_trial("manipulate", "greedy").id
    store.set_status(tid, terminal, success=True if terminal == "completed" else None)
    for status in TrialStatus:
        with pytest.raises(IllegalTransition, match="terminal"):
            store.set_status(tid, status, success=True if status is TrialStatus.COMPLETED else None)
    with pytest.raises(IllegalTransition, match="running"):
        _step(store, tid, depth_frame(0))
    assert store.get_trial(tid).status == terminal
    assert store.steps(tid) == []


def test_life_cycle_rules(store: TrialStore, depth_frame: Depth) -> None:
    tid = store.create_trial("collect", "random", status="pending").id
    assert store.get_trial(tid).started_at is None
    with pytest.raises(IllegalTransition):
        store.set_status(tid, "completed", success=True)  # never ran
    with pytest.raises(IllegalTransition, match="steps need running"):
        _step(store, tid, depth_frame(0))
    assert store.set_status(tid, "running").started_at is not None
    with pytest.raises(IllegalTransition):
        store.set_status(tid, "pending")
    with pytest.raises(IllegalTransition):
        store.set_status(tid, "running")
    store.set_status(tid, "awaiting_reset")
    store.set_status(tid, "running")
    with pytest.raises(ValueError, match="success"):
        store.set_status(tid, "completed")
    with pytest.raises(ValueError, match="success"):
        store.set_status(tid, "aborted", success=False)
    with pytest.raises(ValueError):
        store.set_status(tid, "finished")
    assert store.get_trial(tid).status is TrialStatus.RUNNING
    with pytest.raises(TrialNotFound):
        store.set_status(999, "aborted")
    with pytest.raises(TrialNotFound):
        store.get_trial(999)
    with pytest.raises(ValueError, match="kind"):
        store.create_trial("dance", "greedy")
    with pytest.raises(ValueError, match="pending or running"):
        store.create_trial("collect", "random", status="completed")
    assert issubclass(IllegalTransition, StoreError) and issubclass(StoreError, GrainctlError)


def test_list_trials_pages_newest_first(store: TrialStore) -> None:
    ids = [store.create_trial("collect", "random", seed=i).id for i in range(7)]
    for tid in ids[:3]:
        store.set_status(tid, "aborted")
    assert [t.id for t in store.list_trials(0, 3)] == ids[::-1][:3]
    assert [t.id for t in store.list_trials(3, 3)] == ids[::-1][3:6]
    assert [t.id for t in store.list_trials(6, 3)] == ids[:1]
    assert [t.id for t in store.list_trials(0, 10, status="aborted")] == ids[:3][::-1]
    assert store.count_trials() == 7 and store.count_trials("running") == 4
    with pytest.raises(ValueError):
        store.list_trials(-1, 3)


def test_version_counts_committed_writes_only(store: TrialStore) -> None:
    v0 = store.version
    tid = store.create_trial("collect", "random").id
    store.set_status(tid, "aborted")
    assert store.version == v0 + 2
    store.list_trials()
    store.count_trials()
    assert store.version == v0 + 2  # reads change nothing
    with pytest.raises(StoreError):
        store.set_status(tid + 100, "aborted")  # no such trial: rolled back
    assert store.version == v0 + 2


def test_second_writer_is_refused(store: TrialStore) -> None:
    with pytest.raises(StoreLocked, match="another process"):
        TrialStore(store.root)
    with TrialStore(store.root, readonly=True) as ro, pytest.raises(StoreReadOnly):
        ro.create_trial("collect", "random")


def test_disk_full_gives_clear_error_and_keeps_earlier_steps(
    store: TrialStore, file_ops: FileOps, depth_frame: Depth
) -> None:
    tid = store.create_trial("collect", "random").id
    first = [_step(store, tid, depth_frame(i), i) for i in range(2)]
    file_ops.inject(errno.ENOSPC, after_bytes=5000)
    with pytest.raises(StoreFull, match=r"disk full.*frames/1/2\.png"):
        _step(store, tid, depth_frame(2), 2)
    trial_dir = store.frames_dir / str(tid)
    assert sorted(os.listdir(trial_dir)) == ["0.png", "1.png"]  # no partial, no temp file
    assert store.steps(tid) == first
    for st, i in zip(first, range(2), strict=True):
        assert np.array_equal(store.load_frame(st), depth_frame(i))
    file_ops.inject(None)
    retried = _step(store, tid, depth_frame(2), 2)
    assert retried.index == 2
    assert np.array_equal(store.load_frame(retried), depth_frame(2))
    assert store.check_integrity().ok


def test_read_only_filesystem_gives_clear_error(
    store: TrialStore, file_ops: FileOps, depth_frame: Depth
) -> None:
    tid = store.create_trial("collect", "random").id
    first = _step(store, tid, depth_frame(0))
    file_ops.inject(errno.EROFS)
    with pytest.raises(StoreReadOnly, match="not writable"):
        _step(store, tid, depth_frame(1), 1)
    file_ops.inject(None)
    # The same at the database: a read-only mount refuses every write.
    store.inject_fault("readonly")
    with pytest.raises(StoreReadOnly):
        store.create_trial("collect", "random")
    with pytest.raises(StoreReadOnly):
        store.set_status(tid, "fault", reason="disk")
    with pytest.raises(StoreReadOnly):
        _step(store, tid, depth_frame(1), 1)
    assert store.steps(tid) == [first]
    assert store.get_trial(tid).status is TrialStatus.RUNNING
    store.inject_fault(None)
    assert _step(store, tid, depth_frame(1), 1).index == 1
    assert store.count_trials() == 1


def test_database_full_refuses_new_rows_but_allows_status(
    store: TrialStore, depth_frame: Depth
) -> None:
    tid = store.create_trial("collect", "random").id
    first = _step(store, tid, depth_frame(0))
    store.inject_fault("full")
    big = {"candidates": [[float(i)] * 50 for i in range(200)]}  # needs new pages
    with pytest.raises(StoreFull, match="disk full"):
        store.add_step(tid, None, action_index=1, predictions=big)
    with pytest.raises(StoreFull):
        _step(store, tid, depth_frame(1), 1)
    assert store.steps(tid) == [first]
    # Recording the outcome rewrites an existing page, which a full disk still allows.
    assert store.set_status(tid, "fault", reason="disk full").status is TrialStatus.FAULT
    store.inject_fault(None)
    assert store.check_integrity().ok
    assert store.create_trial("collect", "random").id == tid + 1


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through chmod")
def test_chmod_read_only_folder(store: TrialStore, depth_frame: Depth) -> None:
    tid = store.create_trial("collect", "random").id
    os.chmod(store.frames_dir, 0o555)
    try:
        with pytest.raises(StoreReadOnly):
            _step(store, tid, depth_frame(0))
    finally:
        os.chmod(store.frames_dir, 0o755)
    assert store.steps(tid) == []


def test_integrity_finds_missing_bad_and_orphan_frames(
    store: TrialStore, depth_frame: Depth
) -> None:
    tid = store.create_trial("collect", "random").id
    steps = [_step(store, tid, depth_frame(i), i) for i in range(4)]
    clean = store.check_integrity()
    assert clean.ok and clean.warnings == () and clean.n_frames_checked == 4
    (store.root / steps[1].frame_path).unlink()  # type: ignore[operator]
    (store.root / steps[2].frame_path).write_bytes(b"\x89PNG not really")  # type: ignore[operator]
    orphan = store.frames_dir / str(tid) / "9.png"
    orphan.write_bytes((store.root / steps[0].frame_path).read_bytes())  # type: ignore[operator]
    partial = store.frames_dir / str(tid) / ".4.png.abc123.tmp"
    partial.write_bytes(b"half")
    report = store.check_integrity()
    assert not report.ok
    assert report.missing_frames == (f"trial {tid} step 1: frames/{tid}/1.png",)
    assert len(report.bad_frames) == 1 and "step 2" in report.bad_frames[0]
    assert report.orphan_frames == (f"frames/{tid}/9.png",)
    assert report.partial_files == (f"frames/{tid}/.4.png.abc123.tmp",)
    assert orphan.exists() and partial.exists()  # reported, never deleted
    with pytest.raises(StoreError, match="missing"):
        store.load_frame(steps[1])
    with pytest.raises(StoreError, match="checksum"):
        store.load_frame(steps[2])


def test_non_finite_values_are_stored_as_null(store: TrialStore) -> None:
    tid = store.create_trial("manipulate", "greedy", config={"gain": float("inf")}).id
    st = store.add_step(
        tid, None, action_index=0, predictions={"p": [np.float32(1.5), float("nan")]}
    )
    assert store.get_trial(tid).config == {"gain": None}
    assert store.steps(tid)[0].predictions == {"p": [1.5, None]} == st.predictions
    with pytest.raises(ValueError, match="finite"):
        store.add_step(tid, None, action_index=0, obstacles_before=[(0, float("nan"), 1.0)])
    with pytest.raises(ValueError, match="repeat"):
        store.add_step(tid, None, action_index=0, obstacles_before=[(0, 1, 1), (0, 2, 2)])
    assert len(store.steps(tid)) == 1


def test_readers_in_threads_never_see_partial_state(store: TrialStore) -> None:
    tid = store.create_trial("collect", "random").id
    n = 60
    seen: dict[int, list[int]] = {0: [], 1: []}
    errors: list[BaseException] = []
    stop = threading.Event()

    def reader(k: int) -> None:
        try:
            while not stop.is_set():
                t = store.get_trial(tid)
                st = store.steps(tid)
                # One snapshot per call: the step list is contiguous from 0.
                assert [s.index for s in st] == list(range(len(st)))
                assert t.n_steps <= len(store.steps(tid))
                seen[k].append(len(st))
        except BaseException as err:
            errors.append(err)

    threads = [threading.Thread(target=reader, args=(k,), name=f"reader-{k}") for k in seen]
    for t in threads:
        t.start()
    try:
        for i in range(n):
            store.add_step(tid, None, action_index=i % 15, predictions=[i])
    finally:
        stop.set()
        for t in threads:
            t.join()
    assert not errors, errors
    for counts in seen.values():
        assert counts and counts == sorted(counts)  # commits are never seen to go back
    assert store.get_trial(tid).n_steps == n


def test_closed_store_refuses_and_close_is_idempotent(store_root: Path) -> None:
    s = TrialStore(store_root)
    s.close()
    s.close()
    with pytest.raises(StoreError, match="closed"):
        s.list_trials()
    with TrialStore(store_root) as again:  # the write lock was released
        assert again.count_trials() == 0


def test_trial_writes_reach_on_commit_and_an_outside_stop_sets_the_end(store: TrialStore) -> None:
    """``on_commit`` sees each committed trial row; ``end_override`` replaces the end a
    terminal write asks for (of its trial only), never a step of the life cycle."""
    seen: list[tuple[int, str]] = []
    store.on_commit = lambda record: seen.append((record.id, str(record.status)))
    stopped = store.create_trial("manipulate", "grain", status=TrialStatus.PENDING)
    other = store.create_trial("manipulate", "grain")
    store.end_override = lambda tid: ("estopped", "e-stop") if tid == stopped.id else None
    store.set_status(stopped.id, "running")
    end = store.set_status(stopped.id, "completed", success=True, reason="reached")
    assert (end.status, end.success, end.reason) == ("estopped", None, "e-stop")
    assert store.set_status(other.id, "aborted", reason="operator").status == "aborted"
    assert seen == [
        (stopped.id, "pending"),
        (other.id, "running"),
        (stopped.id, "running"),
        (stopped.id, "estopped"),
        (other.id, "aborted"),
    ]
    with pytest.raises(IllegalTransition):  # a refused write commits nothing
        store.set_status(other.id, "running")
    assert len(seen) == 5
