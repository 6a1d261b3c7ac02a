"""History filters in SQL, the provenance columns and the migration of older stores."""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path

import pytest

from grainctl.store import ObstaclePos, TrialStore
from grainctl.store.filters import FilterError, TrialFilter, parse_time
from grainctl.store.schema import DB_NAME, PROVENANCE_COLS, SCHEMA_SQL, SCHEMA_VERSION

PROV = {
    "checkpoint": "m.pt",
    "checkpoint_sha256": "ab" * 32,
    "settings_sha256": "cd" * 32,
    "config_sha256": None,
    "code_version": "0.1.0+gabc",
}


def _ids(store: TrialStore, **filters: object) -> list[int]:
    f = TrialFilter.parse(**filters)  # type: ignore[arg-type]
    found = [t.id for t in store.list_trials(limit=100, filters=f)]
    assert store.count_trials(filters=f) == len(found)
    return found


def test_filters_select_in_sql(store: TrialStore) -> None:
    a = store.create_trial("manipulate", "grain", task="single").id
    b = store.create_trial("manipulate", "baseline", task="sequential").id
    c = store.create_trial("collect", "same_start", task="plan x entry 0").id
    store.set_status(a, "completed", success=True)
    store.set_status(b, "aborted", reason="operator")
    assert _ids(store) == [c, b, a]
    assert _ids(store, status="completed") == [a]
    assert _ids(store, status="completed, aborted") == [b, a]
    assert _ids(store, method="baseline,grain") == [b, a]
    assert _ids(store, task="single") == [a]
    assert _ids(store, kind="collect") == [c]
    assert _ids(store, kind="manipulate", status="running") == []
    assert _ids(store, ids=f"{a},{c}") == [c, a]
    assert _ids(store, method="telepathy") == []
    # one status argument and a filter together
    f = TrialFilter(kind=("manipulate",))
    assert [t.id for t in store.list_trials(status="aborted", filters=f)] == [b]


def test_time_filters_compare_creation_times(store: TrialStore) -> None:
    first = store.create_trial("collect", "same_start")
    time.sleep(0.01)
    second = store.create_trial("collect", "same_start")
    cut = (first.created_at + second.created_at) / 2
    assert _ids(store, since=str(cut)) == [second.id]
    assert _ids(store, until=str(cut)) == [first.id]
    # since inclusive, until exclusive
    assert _ids(store, since=str(first.created_at), until=str(second.created_at)) == [first.id]
    assert _ids(store, since="2100-01-01") == []
    assert _ids(store, until="2000-01-01T00:00:00Z") == []


def test_parse_time_reads_unix_seconds_and_iso_8601() -> None:
    assert parse_time("since", "1766030400") == 1766030400.0
    assert parse_time("since", "1766030400.5") == 1766030400.5
    assert parse_time("since", "2025-12-18T04:00:00Z") == 1766030400.0
    assert parse_time("since", "2025-12-18T05:00:00+01:00") == 1766030400.0
    assert parse_time("since", "2025-12-18T04:00:00") == 1766030400.0  # no offset: UTC
    assert parse_time("since", "2025-12-18") == 1766016000.0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"since": "yesterday"}, "since"),
        ({"until": "nan"}, "until"),
        ({"since": "-5"}, "since"),
        ({"since": "2026-01-02", "until": "2026-01-01"}, "until"),
        ({"status": "completed,finished"}, "status"),
        ({"kind": "dig"}, "kind"),
        ({"ids": "1,two"}, "ids"),
        ({"ids": "0"}, "ids"),
        ({"method": ",".join(str(i) for i in range(40))}, "method"),
    ],
)
def test_bad_filters_name_their_field(kwargs: dict[str, str], field: str) -> None:
    with pytest.raises(FilterError) as err:
        TrialFilter.parse(**kwargs)
    assert err.value.field == field


def test_provenance_is_recorded_and_read_back(store: TrialStore, store_root: Path) -> None:
    tid = store.create_trial("manipulate", "grain", task="single", provenance=PROV).id
    bare = store.create_trial("manipulate", "baseline", task="single").id
    got = store.get_trial(tid)
    assert {c: getattr(got, c) for c in PROVENANCE_COLS} == PROV
    assert all(getattr(store.get_trial(bare), c) is None for c in PROVENANCE_COLS)
    assert store.list_trials()[1].checkpoint_sha256 == PROV["checkpoint_sha256"]
    with pytest.raises(ValueError, match="unknown"):
        store.create_trial("collect", "same_start", provenance={"digest": "x"})
    store.close()
    with TrialStore(store_root, readonly=True) as ro:
        assert ro.get_trial(tid).code_version == PROV["code_version"]


def test_last_steps_are_each_trials_last(store: TrialStore) -> None:
    a = store.create_trial("collect", "same_start").id
    b = store.create_trial("collect", "same_start").id
    store.create_trial("collect", "same_start")  # no step
    for i in range(3):
        store.add_step(a, None, action_index=i, obstacles_before=[ObstaclePos(0, i, 1.0)])
    store.add_step(b, None, action_index=None)
    last = store.last_steps([a, b, 3, 99])
    assert sorted(last) == [a, b]
    assert last[a].index == 2 and last[a].obstacles_before[0].x_cm == 2.0
    assert last[b].index == 0 and last[b].action_index is None


def _old_store(root: Path) -> None:
    """A store as grainctl wrote it before the provenance columns: one trial, one step."""
    root.mkdir(parents=True)
    (root / "frames").mkdir()
    conn = sqlite3.connect(root / DB_NAME)
    conn.execute("PRAGMA journal_mode=WAL")
    for stmt in SCHEMA_SQL.split(";"):
        if stmt.strip():
            conn.execute(stmt)
    conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
    conn.execute(
        "INSERT INTO trials (kind, method, task, config, targets, seed, status, success, "
        "reason, created_at, started_at, ended_at) VALUES ('manipulate', 'grain', 'single', "
        "'{}', '[]', 4, 'completed', 1, 'reached', 1000.0, 1000.0, 1010.0)"
    )
    conn.execute(
        "INSERT INTO steps (trial_id, idx, recorded_at, action_index, obstacles_before, "
        "obstacles_after, predictions, ground_truth) VALUES (1, 0, 1001.0, 3, '[]', '[]', "
        "'null', 'null')"
    )
    conn.commit()
    conn.close()


def test_an_older_store_opens_lists_and_gains_the_columns(tmp_path: Path) -> None:
    root = tmp_path / "old"
    _old_store(root)
    with TrialStore(root, readonly=True) as ro:  # read-only: nothing is altered
        (old,) = ro.list_trials()
        assert old.id == 1 and old.success is True and old.n_steps == 1
        assert all(getattr(old, c) is None for c in PROVENANCE_COLS)
        assert ro.count_trials(filters=TrialFilter(method=("grain",))) == 1
    with TrialStore(root) as store:
        (old,) = store.list_trials()
        assert old.reason == "reached" and old.checkpoint is None
        new = store.create_trial("manipulate", "grain", task="single", provenance=PROV)
        assert new.checkpoint_sha256 == PROV["checkpoint_sha256"]
        assert store.check_integrity().ok
    with TrialStore(root) as store:  # opening again adds nothing and loses nothing
        assert [t.id for t in store.list_trials()] == [2, 1]
        assert store.get_trial(2).code_version == PROV["code_version"]
    conn = sqlite3.connect(root / DB_NAME)
    cols = [r[1] for r in conn.execute("PRAGMA table_info(trials)")]
    conn.close()
    assert cols[-len(PROVENANCE_COLS) :] == list(PROVENANCE_COLS)


def test_a_stores_provenance_hook_fills_new_trials(store: TrialStore) -> None:
    asked: list[tuple[str, str]] = []

    def of(kind: str, method: str) -> dict[str, str | None]:
        asked.append((kind, method))
        return {**PROV, "checkpoint": f"{method}.pt"}

    store.provenance_of = of
    hooked = store.create_trial("manipulate", "vector", task="single")
    given = store.create_trial("collect", "same_start", provenance={"code_version": "x"})
    assert hooked.checkpoint == "vector.pt" and hooked.settings_sha256 == PROV["settings_sha256"]
    assert given.code_version == "x" and given.checkpoint is None
    assert asked == [("manipulate", "vector")]
