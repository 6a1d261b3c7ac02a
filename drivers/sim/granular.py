"""The simulated granular slope: avalanche physics behind the simulated rig.

Model
-----
The tank (60 x 60 cm of 6 mm BBs, tilted by ``tilt_deg`` about the across-slope
axis) is a height field ``h[v, u]`` on a 2.5 mm grid: the grain surface along the
tank's normal, relative to the prepared (smoothed) surface plane. Frame: ``u``
across the slope (0-60 cm, left to right as the camera sees it), ``v`` downhill
(0-60 cm), origin at the uphill-left corner.

Stability is judged in the gravity frame. Between two neighbouring cells the surface
makes an angle with the horizontal: going downhill ``tilt + atan(drop / dx)``, going
uphill ``atan(rise / dx) - tilt``; across the slope the steepest descent combines
the sideways slope with the tilt (gradient magnitude ``hypot(cos(tilt) * drop / dx,
tan(tilt))``, the local downhill slope taken as the tank's tilt). Each cell carries
its own angles (a critical-slope cellular model: Bak, Tang & Wiesenfeld 1987;
Kadanoff, Nagel, Wu & Zhou 1989), drawn per trial
around the material's angle of repose as a spatially correlated random field
(``repose_std_deg`` over ``repose_corr_cm``): this makes outcomes vary from trial to
trial as real ones do. Converted to height differences per edge these criteria are
linear in ``h`` (the downhill and uphill ones exactly), so relaxation is a threshold
rule on tank-frame heights:

- an edge *starts* to flow when it is steeper than the cell's start angle
  (``repose_deg + hysteresis_deg``) and then relaxes to the stop angle
  (``repose_deg``): the two cells exchange half the excess over the stop angle.
  This start/stop hysteresis is what Daerr & Douady (1999) measured on inclined
  granular layers; with it a disturbed region flows down to the stop angle and
  steepens the edge above it, so the failure retreats upslope (their
  retrogressive, "type B" avalanches) for as far as the margin between the stop
  angle and the tilt allows, and repeated digs at one spot extend it further.
- Exchanges are antisymmetric, so the grain volume is conserved to float rounding
  (the tank walls are closed boundaries).

Relaxation runs until no edge is steeper than its start angle. Red-black sweeps
over pairs of cells are vectorised with numpy (float32) and confined to the bounding
box of what moved in the previous sweep. Long-range transport (a failure retreating
20 cm upslope passes its grains through ~80 cells) is carried by a geometric
multigrid V-cycle: after ``presmooth_sweeps`` on the 2.5 mm grid the heights are
averaged onto 5 mm, 1, 2 and 4 cm grids, relaxed there, and the coarse changes are
interpolated back (bilinear, sum exactly preserved) before the fine grid finishes;
V-cycles repeat until the fine grid settles. A coarse cell takes the weakest angles
of the cells it covers: large-scale flow is set by the weak zones. This is part of
the model, not only of the numerics: with the same parameters, relaxing on the
2.5 mm grid alone moves obstacles less (90th percentile of the displacement per
excavation about 20 % lower, 75th about half) and is some twenty times slower; the
parameters were calibrated with the multigrid (docs/SIMULATION.md).
numpy, not torch: the work is many small array operations on strided views (the
red-black halves of a window of a few thousand cells), where numpy's per-call
overhead is several times lower than torch's on CPU.

The leg
-------
A C-shaped leg (``leg_width_cm`` wide along its axis; hip at one end of the C, so
its tip sweeps a circle of radius ``leg_reach_cm``, the C's 6 cm diameter) turns
about an axis parallel to ``u`` at ``leg_axis_height_cm`` above the prepared
surface. Positive rotation (``turn_leg`` with ``delta_rev > 0``,
``excavate_at(direction=+1)``) moves the tip downhill (+v) at the bottom of its
circle: grains are thrown downhill; negative rotation throws them uphill. The leg is
parked pointing up (angle 0) and digs when its tip passes the bottom (half a
revolution): everything under the swept circle is removed, ``throw_fraction`` of it
lands ``throw_cm`` beyond the end of the sweep in the rotation direction (jittered
per dig), the rest is pushed into a heap just past the sweep. The avalanche that
follows is the world's reaction. Fed one revolution in small deltas, ``turn_leg``
digs exactly once, at the same point of the revolution, so it produces the same
physics as ``excavate_at``.

Obstacles
---------
Rigid bodies resting on the grains (kinds and sizes in
:mod:`rigspec.obstacles`). During an avalanche the net grain flux through every
cell is accumulated on every grid; an obstacle resists the flow under its footprint
up to ``carry_threshold_cm2`` of transported volume per unit width (static friction
on the bed), and beyond it moves with the surface grains, by the excess divided by
the flowing-layer depth ``flow_depth_cm``, scaled by ``mass_rel ** -mass_exponent``
(heavier ones move less). It then slides downhill while the plane fitted to the
grains under it is steeper than its friction angle, stays clear of the other
obstacles, the walls and the parked leg and its hub (it comes to rest against
them, as in the release), and rests on the grains beneath its footprint, sunk by
``sink_cm * mass_rel``. An obstacle in the sweep ahead of the axis is flung out with
the grains. Obstacles hide the grains under them from the camera and are lifted by
grains deposited under them; they do not dam the grain flow.

Limits
------
A height field: no overhangs, no grain inertia beyond the start/stop hysteresis, no
compaction, no obstacle rotation, no grains piling against an obstacle; avalanches
are instantaneous (the world is settled whenever it is looked at). The gantry may
move while the leg is pointing down; it ploughs nothing. At tilts above the loose
repose angle a hand-smoothed surface is held by compaction only; the model keeps it
marginally stable, its stop angle no lower than ``tilt + min_margin_deg``.
See docs/SIMULATION.md for the calibration against the real release.
"""

from __future__ import annotations

import hashlib
import logging
import math
import time
from collections.abc import Generator, Sequence
from dataclasses import dataclass
from typing import TypeVar

import cv2
import numpy as np

from drivers.sim.obstacles import Obstacle, resolve_contacts
from drivers.sim.render import DepthRenderer, RenderConfig, SceneBox
from drivers.sim.world import DepthCameraModel
from rigspec.legs import GANTRY_LEG_NODES, check_placement
from rigspec.obstacles import KINDS, ObstaclePose, shape_of
from rigspec.tank import GANTRY_ORIGIN_CM, TANK_CM, gantry_to_slope

logger = logging.getLogger(__name__)

Box = tuple[int, int, int, int]  # rows i0:i1, columns j0:j1 (half-open)
_T = TypeVar("_T")
_ZERO = np.float32(0.0)
_HALF = np.float32(0.5)


@dataclass(frozen=True)
class GranularConfig:
    """Every physical parameter of the simulated slope (lengths in cm, angles in degrees)."""

    tilt_deg: float = 18.0
    tank_cm: float = TANK_CM  # square tank side
    cell_cm: float = 0.25  # height-field resolution
    bed_depth_cm: float = 15.0  # grains under the prepared surface
    bulk_density_g_cm3: float = 0.72  # 6 mm plastic BBs, random packing
    repose_deg: float = 19.0  # stop angle (mean)
    hysteresis_deg: float = 1.0  # start angle minus stop angle
    repose_std_deg: float = 0.5  # per-cell spread of the angles
    repose_corr_cm: float = 1.0  # correlation length of that spread
    min_margin_deg: float = 0.2  # stop angle never below tilt + this
    roughness_mm: float = 1.0  # RMS roughness of the hand-smoothed surface
    roughness_corr_cm: float = 3.0
    leg_reach_cm: float = 6.0  # tip radius of the swept circle (the C's diameter)
    leg_width_cm: float = 2.0
    leg_axis_height_cm: float = 1.0  # above the prepared surface
    throw_fraction: float = 0.5  # of the swept grains, thrown; the rest pushed into a heap
    throw_cm: float = 3.0  # landing point beyond the end of the sweep
    throw_spread_cm: float = 1.5
    throw_jitter: float = 0.3  # relative per-dig randomness of the throw distance
    flow_depth_cm: float = 0.6  # flowing layer that carries obstacles
    carry_threshold_cm2: float = 0.5  # grain transport an obstacle resists before moving
    mass_exponent: float = 0.7  # obstacle mobility = mass_rel ** -mass_exponent
    obstacle_friction_deg: float = 26.0  # PLA on BBs
    sink_cm: float = 0.1  # hemisphere's sinking into the bed, scaled by its mass
    gantry_origin_cm: tuple[float, float] = GANTRY_ORIGIN_CM  # slope (u, v) of gantry (0, 0) mm
    # where the legs stand (rigspec.legs): CAN node ids on the carriage, and fixed legs'
    # node ids with their slope (u, v) cm (the quadruped)
    gantry_leg_nodes: tuple[int, ...] = GANTRY_LEG_NODES
    fixed_leg_nodes: tuple[int, ...] = ()  # legs at fixed slope positions (quadruped)
    fixed_leg_u_cm: tuple[float, ...] = ()
    fixed_leg_v_cm: tuple[float, ...] = ()
    multigrid_levels: int = 5
    presmooth_sweeps: int = 20
    postsmooth_sweeps: int = 40  # then another V-cycle if the fine grid still moves

    def __post_init__(self) -> None:
        if not 0.0 <= self.tilt_deg <= 35.0:
            raise ValueError("tilt_deg must be within 0-35")
        if not 10.0 <= self.tank_cm <= 200.0:
            raise ValueError("tank_cm must be within 10-200")
        if not 0.05 <= self.cell_cm <= 0.25:
            raise ValueError("cell_cm must be within 0.05-0.25 (2.5 mm or finer)")
        n = self.tank_cm / self.cell_cm
        if abs(n - round(n)) > 1e-6:
            raise ValueError("cell_cm must divide tank_cm")
        if round(n) % (1 << (self.multigrid_levels - 1)) != 0:
            raise ValueError("multigrid_levels: tank_cm / cell_cm must divide by 2**(levels-1)")
        if not 1 <= self.multigrid_levels <= 6:
            raise ValueError("multigrid_levels must be within 1-6")
        if not 1 <= self.presmooth_sweeps <= 1000:
            raise ValueError("presmooth_sweeps must be within 1-1000")
        if not 1 <= self.postsmooth_sweeps <= 100000:
            raise ValueError("postsmooth_sweeps must be within 1-100000")
        if self.bed_depth_cm <= 0.0:
            raise ValueError("bed_depth_cm must be > 0")
        if self.bulk_density_g_cm3 <= 0.0:
            raise ValueError("bulk_density_g_cm3 must be > 0")
        if not 5.0 <= self.repose_deg <= 45.0:
            raise ValueError("repose_deg must be within 5-45")
        if not 0.0 <= self.hysteresis_deg <= 10.0:
            raise ValueError("hysteresis_deg must be within 0-10")
        if not 0.0 <= self.repose_std_deg <= 5.0:
            raise ValueError("repose_std_deg must be within 0-5")
        if self.repose_corr_cm < 0.0:
            raise ValueError("repose_corr_cm must be >= 0")
        if not 0.05 <= self.min_margin_deg <= 10.0:
            raise ValueError("min_margin_deg must be within 0.05-10")
        if self.tilt_deg + self.min_margin_deg + self.hysteresis_deg >= 60.0:
            raise ValueError("tilt_deg + min_margin_deg + hysteresis_deg must stay below 60")
        if not 0.0 <= self.roughness_mm <= 10.0:
            raise ValueError("roughness_mm must be within 0-10")
        if self.roughness_corr_cm <= 0.0:
            raise ValueError("roughness_corr_cm must be > 0")
        if not 0.5 <= self.leg_reach_cm <= 15.0:
            raise ValueError("leg_reach_cm must be within 0.5-15")
        if not 0.25 <= self.leg_width_cm <= 10.0:
            raise ValueError("leg_width_cm must be within 0.25-10")
        if not 0.0 <= self.leg_axis_height_cm < self.leg_reach_cm:
            raise ValueError("leg_axis_height_cm must be >= 0 and below leg_reach_cm")
        if not 0.0 <= self.throw_fraction <= 1.0:
            raise ValueError("throw_fraction must be within 0-1")
        if self.throw_cm < 0.0:
            raise ValueError("throw_cm must be >= 0")
        if self.throw_spread_cm <= 0.0:
            raise ValueError("throw_spread_cm must be > 0")
        if not 0.0 <= self.throw_jitter <= 1.0:
            raise ValueError("throw_jitter must be within 0-1")
        if self.flow_depth_cm <= 0.0:
            raise ValueError("flow_depth_cm must be > 0")
        if self.carry_threshold_cm2 < 0.0:
            raise ValueError("carry_threshold_cm2 must be >= 0")
        if not 0.0 <= self.mass_exponent <= 3.0:
            raise ValueError("mass_exponent must be within 0-3")
        if not 0.0 < self.obstacle_friction_deg < 80.0:
            raise ValueError("obstacle_friction_deg must be within 0-80")
        if not 0.0 <= self.sink_cm <= 2.0:
            raise ValueError("sink_cm must be within 0-2")
        check_placement(
            self.gantry_leg_nodes,
            self.fixed_leg_nodes,
            self.fixed_leg_u_cm,
            self.fixed_leg_v_cm,
            (self.tank_cm, self.tank_cm),
        )

    @property
    def cells(self) -> int:
        return round(self.tank_cm / self.cell_cm)

    def stop_angle_deg(self) -> float:
        """Mean stop angle in effect at this tilt (never below ``tilt + min_margin``)."""
        return max(self.repose_deg, self.tilt_deg + self.min_margin_deg)


@dataclass(frozen=True)
class DigReport:
    """What one excavation did."""

    u_cm: float
    v_cm: float
    direction: int
    removed_cm3: float  # grains the leg swept out
    moved_cm3: float  # grain volume that changed place in the avalanche (half the |dh| sum)
    sweeps: tuple[int, ...]  # relaxation sweeps per multigrid visit


# --- relaxation engine ---------------------------------------------------------------


class _Level:
    """One grid of the multigrid: edge thresholds (cm of height per edge) and fluxes."""

    def __init__(self, phi_stop: np.ndarray, hyst: float, tilt: float, dx: float) -> None:
        self.n = phi_stop.shape[0]
        self.dx = dx
        ps = phi_stop + hyst
        pd = phi_stop
        t2 = math.tan(tilt) ** 2
        lat = dx / math.cos(tilt)
        # source cell -> downhill neighbour, -> uphill neighbour, -> sideways neighbour
        f32 = np.float32
        self.dn_s = (dx * np.tan(ps - tilt)).astype(f32)
        self.dn_d = (dx * np.tan(pd - tilt)).astype(f32)
        self.up_s = (-dx * np.tan(ps + tilt)).astype(f32)  # negated: compared with d < up_s
        self.up_d = (dx * np.tan(pd + tilt)).astype(f32)
        self.lat_s = (lat * np.sqrt(np.maximum(np.tan(ps) ** 2 - t2, 0.0))).astype(f32)
        self.lat_d = (lat * np.sqrt(np.maximum(np.tan(pd) ** 2 - t2, 0.0))).astype(f32)
        self.lat_sn = -self.lat_s
        # net flux (cm of this level's cell height) through v-edges and u-edges
        self.qv = np.zeros((self.n - 1, self.n), f32)
        self.qu = np.zeros((self.n, self.n - 1), f32)

    def relax(
        self, h: np.ndarray, box: Box, max_sweeps: int
    ) -> Generator[None, None, tuple[int, Box]]:
        """Red-black pair exchanges inside ``box`` until nothing moves or ``max_sweeps``.

        A generator that yields after every sweep (so the work can be spread over
        several calls). After each sweep the work shrinks to the bounding box (plus two
        cells) of what moved. Returns the sweeps done and the box still worth relaxing
        (empty when settled).
        """
        sweeps = 0
        while sweeps < max_sweeps and box[1] > box[0] and box[3] > box[2]:
            box = self._sweep(h, box, sweeps % 2 == 0)
            sweeps += 1
            yield
        return sweeps, box

    def _sweep(self, h: np.ndarray, box: Box, forward: bool) -> Box:
        """One sweep: even then odd pairs along v, then along u (reversed when not forward).

        Alternating the order lets a grain packet run downhill, or a failure front run
        upslope, two cells per sweep either way.
        """
        n = self.n
        i0, i1, j0, j1 = box
        sub = h[i0:i1, j0:j1]
        prev = sub.copy()
        cs = slice(j0, j1)
        for p in (0, 1) if forward else (1, 0):
            m = (i1 - i0 - p) // 2
            if m <= 0:
                continue
            ra = slice(i0 + p, i0 + p + 2 * m, 2)
            rb = slice(i0 + p + 1, i0 + p + 2 * m + 1, 2)
            a = h[ra, cs]
            b = h[rb, cs]
            d = a - b
            f = np.where(
                d > self.dn_s[ra, cs],
                d - self.dn_d[ra, cs],
                np.where(d < self.up_s[rb, cs], d + self.up_d[rb, cs], _ZERO),
            )
            f *= _HALF
            a -= f
            b += f
            self.qv[ra, cs] += f
        rs = slice(i0, i1)
        for p in (0, 1) if forward else (1, 0):
            m = (j1 - j0 - p) // 2
            if m <= 0:
                continue
            ca = slice(j0 + p, j0 + p + 2 * m, 2)
            cb = slice(j0 + p + 1, j0 + p + 2 * m + 1, 2)
            a = h[rs, ca]
            b = h[rs, cb]
            d = a - b
            f = np.where(
                d > self.lat_s[rs, ca],
                d - self.lat_d[rs, ca],
                np.where(d < self.lat_sn[rs, cb], d + self.lat_d[rs, cb], _ZERO),
            )
            f *= _HALF
            a -= f
            b += f
            self.qu[rs, ca] += f
        ch = sub != prev
        rows = np.flatnonzero(ch.any(axis=1))
        if rows.size == 0:
            return (0, 0, 0, 0)
        cols = np.flatnonzero(ch.any(axis=0))
        return (
            max(i0 + int(rows[0]) - 2, 0),
            min(i0 + int(rows[-1]) + 3, n),
            max(j0 + int(cols[0]) - 2, 0),
            min(j0 + int(cols[-1]) + 3, n),
        )

    def transport(self) -> tuple[np.ndarray, np.ndarray]:
        """Net transported volume per unit width at cell centres (cm^2): (along u, along v)."""
        tv = np.zeros((self.n, self.n), np.float32)
        tv[:-1] += self.qv
        tv[1:] += self.qv
        tu = np.zeros((self.n, self.n), np.float32)
        tu[:, :-1] += self.qu
        tu[:, 1:] += self.qu
        k = 0.5 * self.dx
        return tu * k, tv * k

    def clear_flux(self) -> None:
        self.qv.fill(0.0)
        self.qu.fill(0.0)


def _run(gen: Generator[None, None, _T]) -> _T:
    """Drive a generator to its end and return its value."""
    while True:
        try:
            next(gen)
        except StopIteration as stop:
            return stop.value  # type: ignore[no-any-return]


def _restrict(a: np.ndarray) -> np.ndarray:
    n, m = a.shape[0] // 2, a.shape[1] // 2
    return a.reshape(n, 2, m, 2).mean(axis=(1, 3))


def _restrict_angles(a: np.ndarray) -> np.ndarray:
    """Coarse-cell angles: the weakest of each 2x2 block."""
    n, m = a.shape[0] // 2, a.shape[1] // 2
    return a.reshape(n, 2, m, 2).min(axis=(1, 3))


class _Relaxer:
    """Multigrid V-cycle over :class:`_Level` grids (finest first)."""

    MAX_SWEEPS = 20000
    MAX_CYCLES = 50

    def __init__(
        self, phi_stop: np.ndarray, hyst: float, tilt: float, dx: float, cfg: GranularConfig
    ):
        self.levels: list[_Level] = []
        p = phi_stop
        for k in range(cfg.multigrid_levels):
            if k:
                p = _restrict_angles(p)
            self.levels.append(_Level(p, hyst, tilt, dx * (1 << k)))
        self.pre = cfg.presmooth_sweeps
        self.post = cfg.postsmooth_sweeps

    def relax(self, h: np.ndarray, box: Box) -> Generator[None, None, tuple[int, ...]]:
        """Relax ``h`` in place starting from ``box``, yielding between sweeps.

        Returns the sweeps done per level visit.
        """
        sweeps: list[int] = []
        for _ in range(self.MAX_CYCLES):
            box, done = yield from self._vcycle(0, h, box, sweeps)
            if done:
                break
        return tuple(sweeps)

    def _vcycle(
        self, k: int, h: np.ndarray, box: Box, sweeps: list[int]
    ) -> Generator[None, None, tuple[Box, bool]]:
        """One V-cycle from level ``k`` down; returns the final box and whether it converged."""
        lev = self.levels[k]
        cap = self.MAX_SWEEPS if k else self.post
        if k == len(self.levels) - 1:
            n_sw, box = yield from lev.relax(h, box, self.MAX_SWEEPS)
            sweeps.append(n_sw)
            return box, True
        n_sw, pbox = yield from lev.relax(h, box, self.pre)
        sweeps.append(n_sw)
        if n_sw < self.pre:  # settled without help from coarser grids
            return pbox, True
        hc = _restrict(h)
        before = hc.copy()
        nc = lev.n // 2
        cbox = (
            max(box[0] // 2 - 2, 0),
            min(box[1] // 2 + 3, nc),
            max(box[2] // 2 - 2, 0),
            min(box[3] // 2 + 3, nc),
        )
        yield from self._vcycle(k + 1, hc, cbox, sweeps)
        delta = hc - before
        ch = delta != 0.0
        rows = np.flatnonzero(ch.any(axis=1))
        if rows.size:
            cols = np.flatnonzero(ch.any(axis=0))
            r0, r1 = max(int(rows[0]) - 1, 0), min(int(rows[-1]) + 2, nc)
            c0, c1 = max(int(cols[0]) - 1, 0), min(int(cols[-1]) + 2, nc)
            d = np.ascontiguousarray(delta[r0:r1, c0:c1])
            # cell-centred bilinear 2x interpolation with clamped borders keeps the sum
            up = cv2.resize(d, (2 * d.shape[1], 2 * d.shape[0]), interpolation=cv2.INTER_LINEAR)
            up[0, 0] += 4.0 * d.sum(dtype=np.float64) - up.sum(dtype=np.float64)
            h[2 * r0 : 2 * r1, 2 * c0 : 2 * c1] += up
            box = (
                min(box[0], 2 * r0),
                max(box[1], 2 * r1),
                min(box[2], 2 * c0),
                max(box[3], 2 * c1),
            )
        n_sw, box = yield from lev.relax(h, box, cap)
        sweeps.append(n_sw)
        return box, n_sw < cap

    def transport(self) -> tuple[np.ndarray, np.ndarray]:
        """Net transport (cm^2 per unit width) on the finest grid, summed over levels."""
        tu, tv = self.levels[0].transport()
        for k, lev in enumerate(self.levels[1:], start=1):
            cu, cv = lev.transport()
            rep = 1 << k
            tu += np.repeat(np.repeat(cu, rep, axis=0), rep, axis=1)
            tv += np.repeat(np.repeat(cv, rep, axis=0), rep, axis=1)
        return tu, tv

    def clear_flux(self) -> None:
        for lev in self.levels:
            lev.clear_flux()


# --- the world -----------------------------------------------------------------------

_PAD_CM = 10.0  # scene margin around the tank (the gantry arm reaches past it)
_ARM_CM = 9.0  # top of the gantry arm above the prepared surface
_LEG_THICK_CM = 0.6
_HUB_CM = 1.5  # half-length along v of the parked leg and its hub
_STEP_BUDGET_S = 0.003  # avalanche work per turn_leg / render_depth call while one runs
# The C is drawn at its angle within the turn, rounded to 1 / this of a revolution: how a
# rotation was summed (in how many steps, so with what float rounding) and how many whole
# turns the leg made before (sin and cos of 2 pi n differ in the last bits) do not change
# a frame.
_LEG_ANGLE_STEPS = 1_000_000_000


@dataclass
class _Leg:
    node: int
    on_gantry: bool
    u: float
    v: float
    rev: float = 0.0


@dataclass
class Slope:
    """A smoothed slope ready for :meth:`GranularWorld.reset`: per-cell stopping angles
    (rad), the relaxer over them, heights (cm, relaxed) and the generator after their
    draws (the obstacles' yaws come next)."""

    seed: int
    phi_stop: np.ndarray
    relaxer: _Relaxer
    h: np.ndarray
    rng: np.random.Generator
    used: bool = False


class GranularWorld:
    """The granular slope as a :class:`drivers.sim.world.World`.

    Not thread-safe by itself: wrap it in :class:`drivers.sim.world.LockedWorld` when
    several emulators drive it. A dig reached through :meth:`turn_leg` runs its
    avalanche a few milliseconds per :meth:`turn_leg` / :meth:`render_depth` call (so an
    emulator thread never stalls behind a whole avalanche); every other query
    finishes it first.
    """

    def __init__(
        self,
        config: GranularConfig | None = None,
        camera: DepthCameraModel | None = None,
        seed: int = 0,
        render: RenderConfig | None = None,
        *,
        reuse_still_frames: bool = False,
    ) -> None:
        """A frame's sensor noise is drawn from the trial's seed and the scene it shows
        (grains, obstacles, the gantry and the leg's angle): the same scene gives the same
        frame, however many frames were rendered before and when. A trial's frames then
        depend only on its seed and what was done, not on the camera's timing.
        ``reuse_still_frames``: while nothing in the scene changes, :meth:`render_depth`
        sends the frame it rendered of it again instead of rendering the same frame anew
        (a streaming camera's idle cost)."""
        self.config = config or GranularConfig()
        self.camera = camera or DepthCameraModel()
        cfg = self.config
        self._n = cfg.cells
        self._dx = cfg.cell_cm
        self._tilt = math.radians(cfg.tilt_deg)
        c = (np.arange(self._n) + 0.5) * self._dx
        self._centres = c  # cell centres along u and v (cm)
        self._pad = round(_PAD_CM / self._dx)
        ns = self._n + 2 * self._pad
        # outside the tank: a frame flush with the prepared surface
        self._scene_base = np.zeros((ns, ns), dtype=np.float32)
        self._renderer = DepthRenderer(
            self.camera,
            render or RenderConfig(),
            (ns, ns),
            (-self._pad * self._dx, -self._pad * self._dx),
            self._dx,
            seed=seed,
        )
        self.gantry_mm = (0.0, 0.0)
        self._legs: dict[int, _Leg] = {}
        for node in cfg.gantry_leg_nodes:
            self._legs[node] = _Leg(node, True, *cfg.gantry_origin_cm)
        for node, u, v in zip(
            cfg.fixed_leg_nodes, cfg.fixed_leg_u_cm, cfg.fixed_leg_v_cm, strict=True
        ):
            self._legs[node] = _Leg(node, False, u, v)
        self._scene: np.ndarray | None = None
        self._frozen: np.ndarray | None = None
        self._job: Generator[None, None, DigReport] | None = None
        self.digs = 0
        self._reuse_still = reuse_still_frames
        # the still scene's frames: (scene array, its boxes, frames rendered, next sent)
        self._still: tuple[np.ndarray, list[SceneBox], np.ndarray] | None = None
        # the digest of the last scene array rendered (the array, its digest)
        self._digest: tuple[np.ndarray, bytes] | None = None
        self.still_frames_sent = 0  # frames sent again instead of rendered
        self._rng = np.random.default_rng(seed)
        self.reset(seed)

    # --- trials ----------------------------------------------------------------------

    def prepare_slope(self, seed: int) -> Slope:
        """The slope of ``seed`` smoothed by hand (new roughness, new per-cell angles,
        relaxed), for one :meth:`reset`. Built from the configuration alone, so it may
        run without the world's lock while the camera goes on rendering: the relaxation
        is the slow part of a reset (seconds on a loaded machine)."""
        cfg = self.config
        rng = np.random.default_rng(int(seed))
        n = self._n
        stop = math.radians(cfg.stop_angle_deg())
        phi = stop + math.radians(cfg.repose_std_deg) * self._field(cfg.repose_corr_cm, rng)
        phi = np.maximum(phi, self._tilt + math.radians(min(cfg.min_margin_deg, 0.1)))
        relaxer = _Relaxer(phi, math.radians(cfg.hysteresis_deg), self._tilt, self._dx, cfg)
        h = ((cfg.roughness_mm / 10.0) * self._field(cfg.roughness_corr_cm, rng)).astype(np.float32)
        _run(relaxer.relax(h, (0, n, 0, n)))
        relaxer.clear_flux()
        return Slope(int(seed), phi, relaxer, h, rng)

    def reset(
        self,
        seed: int | None = None,
        obstacles: Sequence[tuple[str, float, float]] = (),
        slope: Slope | None = None,
    ) -> None:
        """Smooth the slope by hand (new roughness, new per-cell angles) and place obstacles.

        ``obstacles`` are ``(kind, u_cm, v_cm)``; star and cuboid get a random yaw.
        ``slope``: made by :meth:`prepare_slope` for this ``seed`` beforehand (else now).
        """
        for kind, _, _ in obstacles:
            shape_of(kind)  # refuse an unknown kind before touching the slope
        if slope is not None and seed is not None and slope.seed != seed:
            raise ValueError(f"the slope was prepared for seed {slope.seed}, not {seed}")
        if slope is None:
            slope = self.prepare_slope(
                int(self._rng.integers(0, 2**31)) if seed is None else int(seed)
            )
        if slope.used:
            raise ValueError("a prepared slope serves one reset")
        slope.used = True
        self._job = None  # a new trial: an avalanche still running is of the old one
        self._frozen = None
        self.seed = slope.seed
        self._rng = slope.rng  # goes on from the slope's draws: the obstacles' yaws
        self._phi_stop = slope.phi_stop
        self._phi_start = slope.phi_stop + math.radians(self.config.hysteresis_deg)
        self._relaxer = slope.relaxer
        self._h = slope.h
        self._obstacles: list[Obstacle] = []
        for kind, u, v in obstacles:
            self.add_obstacle(kind, u, v)
        self._scene = None
        self.digs = 0
        logger.debug("slope reset: seed %d, %d obstacles", self.seed, len(self._obstacles))

    def _field(self, corr_cm: float, rng: np.random.Generator) -> np.ndarray:
        """Zero-mean, unit-variance Gaussian random field with correlation ``corr_cm``."""
        a: np.ndarray = rng.standard_normal((self._n, self._n))
        sigma = corr_cm / self._dx
        if sigma > 0.3:
            a = np.asarray(cv2.GaussianBlur(a, (0, 0), sigma, borderType=cv2.BORDER_REFLECT))
        s = a.std()
        return (a - a.mean()) / (s if s > 0 else 1.0)

    def add_obstacle(self, kind: str, u_cm: float, v_cm: float, yaw: float | None = None) -> int:
        """Place an obstacle resting on the grains; returns its id."""
        self._finish()
        if kind not in KINDS:
            raise ValueError(f"obstacle kind must be one of {', '.join(KINDS)}, not {kind!r}")
        shape = shape_of(kind)
        if yaw is None:
            yaw = 0.0 if kind.startswith("hemisphere") else float(self._rng.uniform(0, 2 * math.pi))
        ob = Obstacle(len(self._obstacles), shape, float(u_cm), float(v_cm), yaw)
        ob.prev = (ob.u, ob.v)
        self._obstacles.append(ob)
        self._settle_obstacles()
        for o in self._obstacles:
            self._rest(o)
        self._scene = None
        return ob.id

    # --- queries ---------------------------------------------------------------------

    def obstacle_poses(self) -> list[ObstaclePose]:
        """Ground truth of every obstacle (for tests and the recorder, never the policy)."""
        self._finish()
        return [o.pose() for o in self._obstacles]

    def height_map(self) -> np.ndarray:
        """The grain surface (cm along the normal, relative to the prepared plane), ``[v, u]``."""
        self._finish()
        return self._h.copy()

    def total_mass(self) -> float:
        """Grams of grains in the tank."""
        self._finish()
        cfg = self.config
        vol = (
            float(self._h.sum(dtype=np.float64)) * self._dx**2
        ) + cfg.bed_depth_cm * cfg.tank_cm**2
        return vol * cfg.bulk_density_g_cm3

    def surface_height_at(self, u_cm: float, v_cm: float) -> float:
        """Grain surface height (cm) at ``(u, v)``, bilinear between cell centres."""
        self._finish()
        x = min(max(u_cm / self._dx - 0.5, 0.0), self._n - 1.0)
        y = min(max(v_cm / self._dx - 0.5, 0.0), self._n - 1.0)
        j, i = min(int(x), self._n - 2), min(int(y), self._n - 2)
        fx, fy = x - j, y - i
        h = self._h
        top = h[i, j] * (1 - fx) + h[i, j + 1] * fx
        bot = h[i + 1, j] * (1 - fx) + h[i + 1, j + 1] * fx
        return float(top * (1 - fy) + bot * fy)

    def angles_deg(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-cell (stop, start) angles of this trial, degrees, ``[v, u]``."""
        return np.degrees(self._phi_stop), np.degrees(self._phi_start)

    @property
    def avalanche_pending(self) -> bool:
        """A dig reached through ``turn_leg`` whose avalanche is still running."""
        return self._job is not None

    def advance_avalanche(self, budget_s: float) -> bool:
        """Run the pending avalanche for about ``budget_s`` of CPU; True once none is left.
        Lets a caller settle the slope in slices, the world's lock let go between them
        (the camera streams the slope as it was before the dig meanwhile)."""
        self._advance(budget_s)
        return self._job is None

    def leg_position(self, node_id: int) -> tuple[float, float]:
        """Slope position (u, v cm) of leg ``node_id``'s axis centre."""
        leg = self._leg(node_id)
        return leg.u, leg.v

    # --- World protocol --------------------------------------------------------------

    def set_gantry(self, x_mm: float, y_mm: float) -> None:
        to = (float(x_mm), float(y_mm))
        if to != self.gantry_mm and any(leg.on_gantry for leg in self._legs.values()):
            # A dig's avalanche runs its course with the leg where it dug, stopping the
            # obstacles that reach it: on the rig it is over long before the gantry
            # leaves (a trial settles 2 s after a dig), whatever the simulation's CPU.
            self._finish()
        if to == self.gantry_mm:
            return
        self.gantry_mm = to
        for leg in self._legs.values():
            if leg.on_gantry:
                leg.u, leg.v = gantry_to_slope(self.config.gantry_origin_cm, x_mm, y_mm)
        self._scene = None

    def turn_leg(self, node_id: int, delta_rev: float) -> None:
        leg = self._legs.get(node_id)
        if leg is None:
            return  # a leg the world does not know about digs nothing
        before = leg.rev
        leg.rev += delta_rev
        # the tip passes the bottom at half-integer revolutions
        crossings = math.floor(leg.rev - 0.5) - math.floor(before - 0.5)
        for _ in range(abs(crossings)):
            self._finish()
            logger.debug(
                "leg %d digs at (%.2f, %.2f) cm, direction %+d, at %.4f rev",
                node_id,
                leg.u,
                leg.v,
                1 if crossings > 0 else -1,
                leg.rev,
            )
            self._start_job(leg.u, leg.v, 1 if crossings > 0 else -1)
        self._advance(_STEP_BUDGET_S)

    def render_depth(self) -> np.ndarray:
        self._advance(_STEP_BUDGET_S)
        scene, boxes = self._visible_scene(), self.scene_boxes()
        still = self._still
        # _compose() returns the same array until something in the scene changes
        if self._reuse_still and still is not None and still[0] is scene and still[1] == boxes:
            self.still_frames_sent += 1
            return still[2].copy()
        frame = self._renderer.render(scene, self._frame_rng(scene, boxes), boxes)
        self._still = (scene, boxes, frame) if self._reuse_still else None
        return frame.copy() if self._reuse_still else frame

    def _frame_rng(self, scene: np.ndarray, boxes: Sequence[SceneBox]) -> np.random.Generator:
        """The generator of a frame's noise: from the seed and a digest of what it shows."""
        if self._digest is None or self._digest[0] is not scene:
            data = np.ascontiguousarray(scene).data  # the array's bytes, not copied
            self._digest = (scene, hashlib.blake2b(data).digest())
        h = hashlib.blake2b(self._digest[1], digest_size=16)
        h.update(np.asarray(boxes, dtype=np.float64).tobytes())
        words = np.frombuffer(h.digest(), dtype=np.uint32)
        return np.random.default_rng([self.seed, 1, *(int(w) for w in words)])

    def exact_depth_mm(self) -> np.ndarray:
        """The frame without sensor effects, settled: float32 mm, ``(height, width)``."""
        self._finish()
        return self._renderer.exact_depth_mm(self.scene(), self.scene_boxes())

    # --- avalanches in progress ------------------------------------------------------
    #
    # A dig reached through turn_leg becomes a job: the leg's sweep is applied at once,
    # the avalanche runs a few milliseconds per call of turn_leg or render_depth (the
    # emulator threads that call them must not stall), and every other query finishes
    # it first. Until it is done the camera sees the slope as it was before the dig.

    def _start_job(self, u: float, v: float, direction: int) -> None:
        self._frozen = self._compose()
        self._job = self._excavation(u, v, direction)
        next(self._job)  # the dig itself, and the throw

    def _advance(self, budget_s: float) -> None:
        if self._job is None:
            return
        deadline = time.perf_counter() + budget_s
        try:
            while time.perf_counter() < deadline:
                next(self._job)
        except StopIteration:
            self._job = None
            self._frozen = None

    def _finish(self) -> None:
        if self._job is not None:
            _run(self._job)
            self._job = None
            self._frozen = None

    def _visible_scene(self) -> np.ndarray:
        if self._job is not None and self._frozen is not None:
            return self._frozen
        return self._compose()

    # --- excavation ------------------------------------------------------------------

    def excavate_at(self, u_cm: float, v_cm: float, direction: int = 1) -> DigReport:
        """One whole revolution of a leg at ``(u, v)``: dig, throw, avalanche, settle."""
        if direction not in (1, -1):
            raise ValueError("direction must be +1 (throw downhill) or -1 (throw uphill)")
        self._finish()
        return _run(self._excavation(u_cm, v_cm, direction))

    def _excavation(
        self, u_cm: float, v_cm: float, direction: int
    ) -> Generator[None, None, DigReport]:
        """The excavation as a job: the dig at once, then the avalanche, yielding between sweeps."""
        cfg = self.config
        self.digs += 1
        n, dx = self._n, self._dx
        h = self._h
        before = h.copy()
        reach, axis = cfg.leg_reach_cm, cfg.leg_axis_height_cm
        half_w = cfg.leg_width_cm / 2.0
        c = self._centres
        j0, j1 = np.searchsorted(c, [u_cm - half_w, u_cm + half_w], side="left")
        i0, i1 = np.searchsorted(c, [v_cm - reach, v_cm + reach], side="left")
        removed = 0.0
        if j1 > j0 and i1 > i0:
            dv = c[i0:i1] - v_cm
            bottom = axis - np.sqrt(np.maximum(reach * reach - dv * dv, 0.0))
            win = h[i0:i1, j0:j1]
            cut = np.maximum(win - bottom[:, None], 0.0)
            win -= cut
            removed = float(cut.sum())
            self._deposit(cut.sum(axis=0), j0, j1, u_cm, v_cm, direction)
        self._push_obstacles(u_cm, v_cm, direction)
        # relax around the disturbance (the box grows with the avalanche)
        margin = round(2.0 / dx)
        throw = cfg.throw_cm + 3.0 * cfg.throw_spread_cm + reach
        lo_v = v_cm - (reach if direction > 0 else throw)
        hi_v = v_cm + (throw if direction > 0 else reach)
        box = (
            max(int(lo_v / dx) - margin, 0),
            min(int(hi_v / dx) + margin + 1, n),
            max(int((u_cm - half_w - cfg.throw_spread_cm * 2) / dx) - margin, 0),
            min(int((u_cm + half_w + cfg.throw_spread_cm * 2) / dx) + margin + 1, n),
        )
        self._relaxer.clear_flux()
        self._scene = None
        yield
        sweeps = yield from self._relaxer.relax(h, box)
        self._carry_obstacles()
        self._scene = None
        moved = 0.5 * float(np.abs(h - before).sum()) * dx * dx
        return DigReport(u_cm, v_cm, direction, removed * dx * dx, moved, sweeps)

    def _deposit(
        self, col_cells: np.ndarray, j0: int, j1: int, u: float, v: float, sgn: int
    ) -> None:
        """Lay the swept grains (cell-heights per column) down ahead of the sweep."""
        cfg = self.config
        total = float(col_cells.sum())
        if total <= 0.0:
            return
        n, dx, c = self._n, self._dx, self._centres
        reach = cfg.leg_reach_cm
        jitter = 1.0 + cfg.throw_jitter * float(self._rng.standard_normal())
        land = v + sgn * (reach + cfg.throw_cm * max(jitter, 0.0))
        sig = cfg.throw_spread_cm
        lo = max(int((min(land, v) - 4 * sig - reach) / dx), 0)
        hi = min(int((max(land, v) + 4 * sig + reach) / dx) + 1, n)
        rows = c[lo:hi]
        thrown = np.exp(-0.5 * ((rows - land) / sig) ** 2)
        # the heap pushed ahead: from the end of the sweep to one leg width beyond it
        chord = math.sqrt(max(reach**2 - cfg.leg_axis_height_cm**2, 0.0))
        rel = sgn * (rows - v) - chord
        heap = ((rel >= 0.0) & (rel <= cfg.leg_width_cm)).astype(float)
        if heap.sum() == 0.0:
            heap[np.argmin(np.abs(rel))] = 1.0
        if thrown.sum() == 0.0:
            thrown = heap.copy()
        prof = (
            cfg.throw_fraction * thrown / thrown.sum()
            + (1 - cfg.throw_fraction) * heap / heap.sum()
        )
        # across the slope: the leg's columns, widened by the throw's spread
        cols = np.arange(n)
        uc = c - u
        spread = np.exp(
            -0.5 * (np.maximum(np.abs(uc) - cfg.leg_width_cm / 2, 0.0) / (0.5 * sig)) ** 2
        )
        keep = spread > 1e-3
        cols = cols[keep]
        across = spread[keep] / spread[keep].sum()
        self._h[lo:hi, cols[0] : cols[-1] + 1] += total * prof[:, None] * across[None, :]

    # --- obstacles -------------------------------------------------------------------

    def _push_obstacles(self, u: float, v: float, sgn: int) -> None:
        """Obstacles in the sweep ahead of the axis are flung out with the grains."""
        cfg = self.config
        reach, half_w = cfg.leg_reach_cm, cfg.leg_width_cm / 2
        chord = math.sqrt(max(reach**2 - cfg.leg_axis_height_cm**2, 0.0))
        for o in self._obstacles:
            r = o.shape.radius_cm
            ahead = sgn * (o.v - v)
            if abs(o.u - u) < half_w + 0.8 * r and 0.0 <= ahead < chord + 0.8 * r:
                o.v = v + sgn * (chord + r)

    def _keep_off_legs(self) -> None:
        """Obstacles rest against a parked leg and its hub, never inside them."""
        half_w = self.config.leg_width_cm / 2
        for leg in self._legs.values():
            for o in self._obstacles:
                r = o.shape.radius_cm
                # the hub and the parked C occupy a box around the axis
                du = o.u - leg.u
                dv = o.v - leg.v
                cu = min(max(du, -half_w), half_w)
                cv = min(max(dv, -_HUB_CM), _HUB_CM)
                gu, gv = du - cu, dv - cv
                dist = math.hypot(gu, gv)
                if dist >= r:
                    continue
                if dist > 1e-9:
                    o.u = leg.u + cu + gu / dist * r
                    o.v = leg.v + cv + gv / dist * r
                else:
                    # centre inside the box: back out on the side it came from, else the
                    # nearest side
                    pu, pv = o.prev[0] - leg.u, o.prev[1] - leg.v
                    sides = (
                        (pu - half_w, half_w - du, r + half_w - du, 0.0),
                        (-half_w - pu, du + half_w, -(r + half_w + du), 0.0),
                        (pv - _HUB_CM, _HUB_CM - dv, 0.0, r + _HUB_CM - dv),
                        (-_HUB_CM - pv, dv + _HUB_CM, 0.0, -(r + _HUB_CM + dv)),
                    )
                    came = max(sides)
                    _, _, mu, mv = came if came[0] > 0.0 else min(sides, key=lambda e: e[1])
                    o.u += mu
                    o.v += mv

    def _carry_obstacles(self) -> None:
        if not self._obstacles:
            return
        cfg = self.config
        for o in self._obstacles:
            o.prev = (o.u, o.v)
        tu, tv = self._relaxer.transport()
        for o in self._obstacles:
            mask, sl = self._footprint(o)
            if mask is None:
                continue
            mu = float(tu[sl][mask].mean())
            mv = float(tv[sl][mask].mean())
            mag = math.hypot(mu, mv)
            if mag <= cfg.carry_threshold_cm2:
                continue
            # transport beyond the threshold carries the obstacle along the flow
            move = (mag - cfg.carry_threshold_cm2) / cfg.flow_depth_cm
            move *= o.shape.mass_rel ** (-cfg.mass_exponent)
            o.u += mu / mag * move
            o.v += mv / mag * move
        self._settle_obstacles()
        for o in self._obstacles:
            self._slide(o)
        self._settle_obstacles()
        for o in self._obstacles:
            self._rest(o)

    def _settle_obstacles(self) -> None:
        for _ in range(3):
            self._keep_off_legs()
            resolve_contacts(self._obstacles, 0.0, self.config.tank_cm)

    def _footprint(self, o: Obstacle) -> tuple[np.ndarray | None, tuple[slice, slice]]:
        """Boolean footprint of ``o`` on the grid and the window it lives in."""
        dx, n, c = self._dx, self._n, self._centres
        r = o.shape.radius_cm
        j0, j1 = max(int((o.u - r) / dx), 0), min(int((o.u + r) / dx) + 1, n)
        i0, i1 = max(int((o.v - r) / dx), 0), min(int((o.v + r) / dx) + 1, n)
        sl = (slice(i0, i1), slice(j0, j1))
        if i1 <= i0 or j1 <= j0:
            return None, sl
        du, dv = np.meshgrid(c[j0:j1] - o.u, c[i0:i1] - o.v)
        mask = np.isfinite(o.shape.height_patch(du, dv, o.yaw))
        if not mask.any():
            return None, sl
        return mask, sl

    def _slope_under(self, o: Obstacle) -> tuple[float, float, float]:
        """Downhill gravity-frame slope under ``o``: (across, along, magnitude)."""
        mask, sl = self._footprint(o)
        if mask is None or mask.sum() < 6:
            return 0.0, math.tan(self._tilt), math.tan(self._tilt)
        win = self._h[sl]
        iv, iu = np.nonzero(mask)
        z = win[iv, iu]
        a = np.column_stack([iu * self._dx, iv * self._dx, np.ones_like(z)])
        (gu, gv, _), *_ = np.linalg.lstsq(a, z, rcond=None)
        t = math.tan(self._tilt)
        su = -gu * math.cos(self._tilt)
        sv = t - gv
        return su, sv, math.hypot(su, sv)

    def _slide(self, o: Obstacle) -> None:
        mu = math.tan(math.radians(self.config.obstacle_friction_deg))
        step = 0.5
        for _ in range(40):
            su, sv, s = self._slope_under(o)
            if s <= mu:
                return
            o.u += step * su / s
            o.v += step * sv / s
            t = self.config.tank_cm
            r = o.shape.radius_cm
            o.u, o.v = min(max(o.u, r), t - r), min(max(o.v, r), t - r)

    def _rest(self, o: Obstacle) -> None:
        mask, sl = self._footprint(o)
        base = (
            float(self._h[sl][mask].mean())
            if mask is not None
            else self.surface_height_at(o.u, o.v)
        )
        o.z = base - self.config.sink_cm * o.shape.mass_rel

    # --- scene -----------------------------------------------------------------------

    def scene(self) -> np.ndarray:
        """Height map of the grains and obstacles (cm, float32), tank plus margins."""
        self._finish()
        return self._compose()

    def _compose(self) -> np.ndarray:
        if self._scene is not None:
            return self._scene
        s = self._scene_base.copy()
        p, n, dx = self._pad, self._n, self._dx
        s[p : p + n, p : p + n] = self._h
        gx = (np.arange(s.shape[0]) - p + 0.5) * dx  # scene cell centres (cm)
        for o in self._obstacles:
            r = o.shape.radius_cm
            j0, j1 = int((o.u - r) / dx) + p, int((o.u + r) / dx) + p + 2
            i0, i1 = int((o.v - r) / dx) + p, int((o.v + r) / dx) + p + 2
            du, dv = np.meshgrid(gx[j0:j1] - o.u, gx[i0:i1] - o.v)
            top = o.z + o.shape.height_patch(du, dv, o.yaw)
            win = s[i0:i1, j0:j1]
            np.fmax(win, top.astype(np.float32), out=win)
        self._scene = s
        return s

    def scene_boxes(self) -> list[SceneBox]:
        """Solid parts above the grains as boxes (u0, u1, v0, v1, top), all in cm."""
        cfg = self.config
        axis, reach = cfg.leg_axis_height_cm, cfg.leg_reach_cm
        half_w = cfg.leg_width_cm / 2
        t = _LEG_THICK_CM / 2
        out: list[SceneBox] = []
        for leg in self._legs.values():
            # the C: a half circle from the axis (hip) to the tip, in the v-z plane
            turn = round(leg.rev * _LEG_ANGLE_STEPS) % _LEG_ANGLE_STEPS  # integer steps
            ang = 2.0 * math.pi * (turn / _LEG_ANGLE_STEPS)
            ev, ez = -math.sin(ang), math.cos(ang)  # hip -> tip (v, z)
            qv, qz = ez, -ev  # the side the C bulges to
            sa = np.linspace(0.0, math.pi, 13)
            a = 0.5 * reach * (1.0 - np.cos(sa))
            b = 0.5 * reach * np.sin(sa)
            pv = leg.v + a * ev + b * qv
            pz = axis + a * ez + b * qz
            for k in range(len(sa) - 1):  # one box per chord of the arc, overlapping
                v0, v1 = sorted((float(pv[k]), float(pv[k + 1])))
                top = max(float(pz[k]), float(pz[k + 1]))
                out.append((leg.u - half_w, leg.u + half_w, v0 - t, v1 + t, top + t))
            # motor and hub beside the leg, toward the arm
            out.append(
                (leg.u - half_w - 4.0, leg.u - half_w, leg.v - _HUB_CM, leg.v + _HUB_CM, axis + 2.0)
            )
            if leg.on_gantry:
                # the gantry's downhill-running arm, left of the leg, out past the tank's edge
                out.append(
                    (
                        leg.u - half_w - 9.0,
                        leg.u - half_w - 4.0,
                        leg.v - 3.0,
                        cfg.tank_cm + _PAD_CM,
                        _ARM_CM,
                    )
                )
        return out

    # --- helpers -----------------------------------------------------------------------

    def _leg(self, node_id: int) -> _Leg:
        try:
            return self._legs[node_id]
        except KeyError:
            raise ValueError(f"no leg with node id {node_id}") from None

    @property
    def renderer(self) -> DepthRenderer:
        return self._renderer

    @property
    def rng(self) -> np.random.Generator:
        return self._rng
