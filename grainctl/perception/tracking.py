"""Obstacle identities across steps: optimal assignment with a gating distance.

Each update matches the frame's detections to the current tracks by minimum total
cost (Hungarian algorithm, :func:`assign`). The cost is the distance moved with its
downhill part scaled by ``downhill_weight`` and its uphill part by ``uphill_weight``
(avalanches carry obstacles downhill; they seldom climb), capped at ``gate_cm``; a
pair costing the cap is not a match, so a far pair never displaces a near one. A
track that finds no detection keeps its last position and counts a miss; a
detection that finds no track starts a new one while there is room. With
``expected`` set (the trial knows how many obstacles it has), tracks never die, no
more than ``expected`` are created, and once all exist a lost track takes the nearest
unclaimed detection whatever its distance (an obstacle that was hidden and moved far).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)


def assign(cost: np.ndarray) -> list[tuple[int, int]]:
    """Minimum-cost assignment of an ``(n, m)`` cost matrix: ``(row, col)`` pairs, one per
    row or column, whichever is fewer (Hungarian algorithm, shortest augmenting paths)."""
    c = np.asarray(cost, dtype=np.float64)
    if c.ndim != 2:
        raise ValueError("cost must be a 2-D matrix")
    n, m = c.shape
    if n == 0 or m == 0:
        return []
    transposed = n > m
    if transposed:
        c = c.T
        n, m = m, n
    # rows 1..n assigned to columns 1..m; potentials u, v; p[j] = row at column j
    u = np.zeros(n + 1)
    v = np.zeros(m + 1)
    p = np.zeros(m + 1, dtype=np.int64)
    way = np.zeros(m + 1, dtype=np.int64)
    for i in range(1, n + 1):
        p[0] = i
        j0 = 0
        minv = np.full(m + 1, np.inf)
        used = np.zeros(m + 1, dtype=bool)
        while True:
            used[j0] = True
            i0 = p[j0]
            cur = c[i0 - 1, :] - u[i0] - v[1:]
            free = ~used[1:]
            better = free & (cur < minv[1:])
            minv[1:][better] = cur[better]
            way[1:][better] = j0
            cand = np.where(free, minv[1:], np.inf)
            j1 = int(np.argmin(cand)) + 1
            delta = cand[j1 - 1]
            u[p[used]] += delta
            v[used] -= delta
            minv[1:][free] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while True:
            j1 = int(way[j0])
            p[j0] = p[j1]
            j0 = j1
            if j0 == 0:
                break
    pairs = [(int(p[j]) - 1, j - 1) for j in range(1, m + 1) if p[j] != 0]
    if transposed:
        pairs = [(b, a) for a, b in pairs]
    return sorted(pairs)


@dataclass(frozen=True)
class Track:
    id: int
    u_cm: float
    v_cm: float
    height_cm: float
    area_cm2: float
    missed: int = 0  # consecutive frames without a detection; 0: seen in this frame
    seen: int = 1  # frames with a detection


class Tracker:
    """Identities of up to ``max_tracks`` obstacles across frames."""

    def __init__(
        self,
        gate_cm: float = 8.0,
        max_missed: int = 5,
        max_tracks: int = 4,
        expected: int | None = None,
        downhill_weight: float = 0.5,
        uphill_weight: float = 1.5,
    ) -> None:
        if not gate_cm > 0:
            raise ValueError("gate_cm must be > 0")
        if max_missed < 0:
            raise ValueError("max_missed must be >= 0")
        if max_tracks < 1:
            raise ValueError("max_tracks must be >= 1")
        if expected is not None and not 1 <= expected <= max_tracks:
            raise ValueError("expected must be within 1..max_tracks")
        if not (downhill_weight > 0 and uphill_weight > 0):
            raise ValueError("downhill_weight and uphill_weight must be > 0")
        self.downhill_weight = float(downhill_weight)
        self.uphill_weight = float(uphill_weight)
        self.gate_cm = float(gate_cm)
        self.max_missed = int(max_missed)
        self.max_tracks = int(max_tracks)
        self.expected = expected
        self.tracks: list[Track] = []
        self.frames = 0
        self._next_id = 0

    def copy(self) -> Tracker:
        out = Tracker(
            self.gate_cm,
            self.max_missed,
            self.max_tracks,
            self.expected,
            self.downhill_weight,
            self.uphill_weight,
        )
        out.tracks = list(self.tracks)
        out.frames = self.frames
        out._next_id = self._next_id
        return out

    @property
    def capacity(self) -> int:
        return self.expected if self.expected is not None else self.max_tracks

    def cost(
        self, tracks: Sequence[Track], dets: Sequence[tuple[float, float, float, float]]
    ) -> np.ndarray:
        """``(len(tracks), len(dets))`` weighted distance (cm) from each track to each
        detection."""
        du = np.array([d[0] for d in dets])[None, :] - np.array([t.u_cm for t in tracks])[:, None]
        dv = np.array([d[1] for d in dets])[None, :] - np.array([t.v_cm for t in tracks])[:, None]
        dv = np.where(dv > 0, dv * self.downhill_weight, -dv * self.uphill_weight)
        return np.hypot(du, dv)

    def update(self, detections: Sequence[tuple[float, float, float, float]]) -> list[Track]:
        """Feed one frame's detections ``(u_cm, v_cm, height_cm, area_cm2)``; returns the
        live tracks (by id) with ``missed == 0`` for those seen in this frame."""
        self.frames += 1
        dets = list(detections)
        tracks = self.tracks
        matched: dict[int, int] = {}  # track index -> detection index
        if tracks and dets:
            cost = np.minimum(self.cost(tracks, dets), self.gate_cm)
            for ti, di in assign(cost):
                if cost[ti, di] < self.gate_cm:
                    matched[ti] = di
        free_dets = [i for i in range(len(dets)) if i not in matched.values()]
        lost = [i for i in range(len(tracks)) if i not in matched]
        if self.expected is not None and len(tracks) >= self.expected and lost and free_dets:
            # every obstacle has a track: a lost one takes the nearest unclaimed detection
            d = self.cost([tracks[i] for i in lost], [dets[j] for j in free_dets])
            for a, b in assign(d):
                logger.debug("track %d re-found %.1f cm away", tracks[lost[a]].id, d[a, b])
                matched[lost[a]] = free_dets[b]
            free_dets = [i for i in free_dets if i not in matched.values()]
        out: list[Track] = []
        for ti, tr in enumerate(tracks):
            if ti in matched:
                u, v, hgt, area = dets[matched[ti]]
                out.append(
                    Track(tr.id, float(u), float(v), float(hgt), float(area), 0, tr.seen + 1)
                )
            elif self.expected is not None or tr.missed < self.max_missed:
                out.append(dataclasses.replace(tr, missed=tr.missed + 1))
            else:
                logger.debug("track %d dropped after %d missed frames", tr.id, tr.missed + 1)
        # new tracks, most prominent detections first, while there is room
        for di in sorted(free_dets, key=lambda i: -dets[i][2] * dets[i][3]):
            if len(out) >= self.capacity:
                logger.debug("detection at (%.1f, %.1f) cm ignored: tracker full", *dets[di][:2])
                continue
            u, v, hgt, area = dets[di]
            out.append(Track(self._next_id, float(u), float(v), float(hgt), float(area)))
            self._next_id += 1
        self.tracks = sorted(out, key=lambda t: t.id)
        return list(self.tracks)
