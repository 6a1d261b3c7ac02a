"""Identity tracking: optimal assignment, gating, misses, the obstacle count."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from grainctl.perception.tracking import Tracker, assign


def _brute(cost: np.ndarray) -> float:
    n, m = cost.shape
    if n <= m:
        return min(
            sum(cost[i, p[i]] for i in range(n)) for p in itertools.permutations(range(m), n)
        )
    return _brute(cost.T)


@pytest.mark.parametrize("shape", [(1, 1), (3, 3), (4, 4), (2, 5), (5, 3), (6, 6)])
def test_assign_is_optimal_and_one_to_one(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(sum(shape))
    for _ in range(20):
        cost = rng.uniform(0, 10, shape)
        pairs = assign(cost)
        assert len(pairs) == min(shape)
        rows, cols = zip(*pairs, strict=True)
        assert len(set(rows)) == len(rows) and len(set(cols)) == len(cols)
        assert sum(cost[i, j] for i, j in pairs) == pytest.approx(_brute(cost))
    assert assign(np.zeros((0, 3))) == []


def _det(u: float, v: float) -> tuple[float, float, float, float]:
    return (u, v, 2.2, 12.0)


def test_ids_survive_motion_and_a_missed_frame() -> None:
    tr = Tracker(gate_cm=8.0, max_missed=2, max_tracks=4)
    pos = {0: (20.0, 20.0), 1: (40.0, 20.0), 2: (20.0, 40.0), 3: (40.0, 40.0)}
    first = tr.update([_det(*pos[k]) for k in (2, 0, 3, 1)])
    # ids follow the first frame's order of prominence (all equal here): one per obstacle
    ids = {t.id: (t.u_cm, t.v_cm) for t in first}
    owner = {tid: next(k for k, p in pos.items() if p == xy) for tid, xy in ids.items()}
    rng = np.random.default_rng(1)
    for step in range(6):
        pos = {k: (u + rng.uniform(-1, 1), v + rng.uniform(1, 4)) for k, (u, v) in pos.items()}
        hidden = 1 if step == 2 else None  # obstacle 1 is not seen in this frame
        dets = [_det(*p) for k, p in pos.items() if k != hidden]
        rng.shuffle(dets)
        tracks = tr.update(dets)
        assert len(tracks) == 4
        for t in tracks:
            if owner[t.id] == hidden:
                assert t.missed == 1  # held at its last position
            else:
                assert t.missed == 0
                assert (t.u_cm, t.v_cm) == pytest.approx(pos[owner[t.id]])


def test_an_obstacle_overtaking_another_downhill_keeps_its_id() -> None:
    # the crossing seen in simulation: one star slides 9 cm downhill past another
    tr = Tracker(gate_cm=8.0, max_tracks=4, expected=2)
    a, b = tr.update([_det(37.2, 42.4), _det(42.6, 45.6)])
    tracks = tr.update([_det(38.6, 50.8), _det(42.4, 45.6)])
    by_id = {t.id: (t.u_cm, t.v_cm) for t in tracks}
    assert by_id[a.id] == pytest.approx((38.6, 50.8))
    assert by_id[b.id] == pytest.approx((42.4, 45.6))


def test_gating_refuses_a_far_jump_without_an_expected_count() -> None:
    tr = Tracker(gate_cm=5.0, max_missed=1, max_tracks=4)
    (t0,) = tr.update([_det(10.0, 10.0)])
    tracks = tr.update([_det(10.0, 30.0)])  # 20 cm away: another obstacle
    assert {t.id for t in tracks} == {t0.id, t0.id + 1}
    assert next(t for t in tracks if t.id == t0.id).missed == 1
    tracks = tr.update([_det(10.0, 30.5)])
    assert [t.id for t in tracks] == [t0.id + 1]  # the unseen one dropped after max_missed


def test_with_an_expected_count_tracks_never_die_and_take_far_detections() -> None:
    tr = Tracker(gate_cm=5.0, max_missed=0, max_tracks=4, expected=2)
    first = tr.update([_det(10.0, 10.0), _det(30.0, 10.0), _det(50.0, 10.0)])
    assert len(first) == 2  # no more tracks than obstacles
    ids = sorted(t.id for t in first)
    for _ in range(4):
        tracks = tr.update([_det(10.0, 10.5)])
        assert sorted(t.id for t in tracks) == ids
    # the hidden one comes back 15 cm downhill: beyond the gate, but it is the only one left
    tracks = tr.update([_det(10.0, 11.0), _det(30.0, 25.0)])
    assert all(t.missed == 0 for t in tracks)
    assert sorted(t.id for t in tracks) == ids


def test_tracker_copy_is_independent() -> None:
    tr = Tracker()
    tr.update([_det(10.0, 10.0)])
    cp = tr.copy()
    cp.update([_det(11.0, 12.0)])
    assert tr.tracks[0].u_cm == 10.0 and cp.tracks[0].u_cm == 11.0
    assert tr.frames == 1 and cp.frames == 2


def test_tracker_validates_its_settings() -> None:
    with pytest.raises(ValueError, match="gate_cm"):
        Tracker(gate_cm=0.0)
    with pytest.raises(ValueError, match="expected"):
        Tracker(max_tracks=4, expected=5)
