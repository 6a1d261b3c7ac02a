"""ModelPredictor on the shipped small checkpoint and a simulated frame, and make_policy."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from drivers.sim.granular import GranularWorld
from grainctl.errors import GrainctlError
from grainctl.model import build_model, inference, preset
from grainctl.model.checkpoint import Checkpoint, CheckpointError, save_checkpoint
from grainctl.perception import Calibration, Observation, PerceptionConfig, calibrate, observe
from grainctl.perception.sim import render_frame
from grainctl.policy import (
    METHODS,
    BaselinePolicy,
    Candidate,
    DecisionInput,
    GrainPlusPolicy,
    GreedyPolicy,
    ModelOutcomes,
    PlanPolicy,
    PolicyError,
    make_policy,
)
from grainctl.policy.predictor import ModelPredictor
from grainctl.representations import Preprocessing, action_images
from grainctl.resources import SHIPPED_MODELS

SMALL = SHIPPED_MODELS["grain-release-small"]
HOME_MM = (0.0, 0.0)

pytestmark = pytest.mark.skipif(not SMALL.is_file(), reason=f"{SMALL} not present")


@pytest.fixture(scope="module")
def world() -> GranularWorld:
    w = GranularWorld(seed=21)
    w.set_gantry(*HOME_MM)
    return w


@pytest.fixture(scope="module")
def calib(world: GranularWorld) -> Calibration:
    world.reset(21)
    world.set_gantry(*HOME_MM)
    return calibrate(render_frame(world), PerceptionConfig())


@pytest.fixture(scope="module")
def obs2(world: GranularWorld, calib: Calibration) -> Observation:
    """Two hemispheres upslope of the grid, 12 cm apart."""
    world.reset(3, obstacles=[("hemisphere", 24.0, 22.0), ("hemisphere", 36.0, 22.0)])
    world.set_gantry(*HOME_MM)
    obs = observe(render_frame(world), calib, gantry_mm=HOME_MM, expected=2)
    assert len(obs.obstacles) == 2
    return obs


@pytest.fixture(scope="module")
def predictor(calib: Calibration) -> ModelPredictor:
    return ModelPredictor(SMALL, calib)


def _grid(calib: Calibration) -> tuple[Candidate, ...]:
    return tuple(
        Candidate(i, (float(u), float(v))) for i, (u, v) in enumerate(calib.grid_slope_cm())
    )


@pytest.fixture
def spy(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[tuple[torch.Tensor, ...]]]:
    """Every outermost call of inference.decide_levels, with its tensors (an ensemble's
    members are decided inside that one call)."""
    calls: list[tuple[torch.Tensor, ...]] = []
    real = inference.decide_levels
    depth = [0]

    def counting(model: Any, *args: torch.Tensor) -> torch.Tensor:
        if depth[0] == 0:
            calls.append(tuple(a.clone() for a in args))
        depth[0] += 1
        try:
            return real(model, *args)
        finally:
            depth[0] -= 1

    monkeypatch.setattr(inference, "decide_levels", counting)
    yield calls


def test_predictions_are_finite_and_near_the_obstacles_in_one_model_call(
    predictor: ModelPredictor,
    calib: Calibration,
    obs2: Observation,
    spy: list[tuple[torch.Tensor, ...]],
) -> None:
    cands = _grid(calib)
    positions = obs2.centres_cm()
    calls = predictor.calls
    out = predictor.predict(obs2, positions, cands)
    assert len(spy) == 1 and predictor.calls == calls + 1
    x, pos, act, axy = spy[0]
    assert x.shape == (2, 6, 128, 128) and x.dtype == torch.uint8
    assert act.shape == (15, 128, 128) and axy.shape == (15, 2) and pos.shape == (2, 2)
    assert set(out) == set(positions)
    for ident, pred in out.items():
        assert pred.shape == (15, 2) and np.isfinite(pred).all()
        dist = np.hypot(*(pred - np.asarray(positions[ident])).T)
        assert dist.max() < 6.0, (ident, dist)
    assert set(predictor.last_timing_ms) >= {"model_ms", "total_ms"}


def test_each_obstacle_is_predicted_with_the_other_masked(
    predictor: ModelPredictor,
    calib: Calibration,
    obs2: Observation,
    spy: list[tuple[torch.Tensor, ...]],
) -> None:
    # a change image with something everywhere, so that masking shows in Δx too
    obs = dataclasses.replace(obs2, dx_t=np.full_like(obs2.dx_t, 100))
    predictor.predict(obs, obs.centres_cm(), _grid(calib))
    x = spy[0][0].numpy()  # (K, 6, H, W): Δx RGB, x RGB
    a, b = obs.obstacles
    for k, (me, other) in enumerate(((a, b), (b, a))):
        ox, oy = (round(c) for c in other.model_xy)
        mx, my = (round(c) for c in me.model_xy)
        assert (x[k, :3, oy - 2 : oy + 3, ox - 2 : ox + 3] == 0).all()  # other: Δx zeroed
        patch = x[k, 3:, oy - 2 : oy + 3, ox - 2 : ox + 3].reshape(3, -1)
        assert (patch == patch[:, :1]).all()  # other: x filled with one colour
        orig = np.moveaxis(obs.x_t[oy - 2 : oy + 3, ox - 2 : ox + 3], -1, 0).reshape(3, -1)
        assert not (orig == orig[:, :1]).all()  # ... where the frame showed the obstacle
        assert (x[k, :3, my - 2 : my + 3, mx - 2 : mx + 3] == 100).all()  # self: untouched
        np.testing.assert_array_equal(x[k, 3:, my, mx], obs.x_t[my, mx])


def test_model_frame_is_the_release_map_and_round_trips(
    predictor: ModelPredictor, calib: Calibration
) -> None:
    uv = np.array([[u, v] for u in (8.0, 22.0, 30.0, 47.5) for v in (5.0, 30.0, 52.0)])
    m = predictor.to_model_frame(uv)
    k = predictor.checkpoint.preprocessing.cm_per_unit
    to_release = calib.release_map()
    for (u, v), got in zip(uv, m, strict=True):
        assert got == pytest.approx(np.multiply(to_release(u, v), k), abs=1e-9)
    np.testing.assert_allclose(predictor.from_model_frame(m), uv, atol=1e-6)
    # the centre of the grid lies near the middle of the view
    assert 0.3 * k < m[:, 0].mean() < 0.7 * k


def test_image_frame_goes_through_the_checkpoints_label_map(calib: Calibration) -> None:
    pred = ModelPredictor(SMALL, calib, position_frame="image")
    uv = np.array([[30.0, 30.0], [12.0, 44.0]])
    m = pred.to_model_frame(uv)
    sx, ox, sy, oy = pred.checkpoint.preprocessing.label_to_view
    mx, my = calib.slope_to_model(uv[:, 0], uv[:, 1], calib.config.label_height_cm)
    np.testing.assert_allclose(m[:, 0] * sx + ox, mx, atol=1e-9)
    np.testing.assert_allclose(m[:, 1] * sy + oy, my, atol=1e-9)
    np.testing.assert_allclose(pred.from_model_frame(m), uv, atol=1e-6)
    with pytest.raises(ValueError, match="position_frame"):
        ModelPredictor(SMALL, calib, position_frame="colour")


def _square_centre(img: np.ndarray) -> tuple[float, float]:
    ys, xs = np.nonzero(img)
    return float(xs.mean()), float(ys.mean())


def test_grid_candidates_use_the_checkpoints_images_and_legs_their_own(
    predictor: ModelPredictor, calib: Calibration
) -> None:
    cands = _grid(calib)
    imgs, xy = predictor.action_tensors(cands)
    grid = predictor.checkpoint.preprocessing.grid
    np.testing.assert_array_equal(imgs.numpy(), action_images(grid))
    np.testing.assert_allclose(xy.numpy(), grid.centers())
    assert predictor.action_tensors(cands)[0] is imgs  # built once, reused
    # the quadruped's legs: node ids, digging off the grid
    legs = (Candidate(1, (22.0, 42.0)), Candidate(2, (38.0, 42.0)))
    limgs, lxy = predictor.action_tensors(legs)
    for cand, img, c in zip(legs, limgs.numpy(), lxy.numpy(), strict=True):
        want = np.array(calib.slope_to_model(*cand.at_cm, 0.0), dtype=np.float64)
        assert math.dist(_square_centre(img), want) <= 1.0
        assert math.dist(tuple(c), want) < 1e-4
        assert np.count_nonzero(img) == 21 * 21


def test_a_grid_the_calibration_puts_elsewhere_gets_images_at_its_projection(
    calib: Calibration,
) -> None:
    cfg = dataclasses.replace(calib.config, grid_centre_mm=(327.0, 354.0))  # 3 cm across
    moved = dataclasses.replace(calib, config=cfg)
    pred = ModelPredictor(SMALL, moved)
    imgs, xy = pred.action_tensors(_grid(moved))
    projected = moved.grid_model_px()
    np.testing.assert_allclose(xy.numpy(), projected, atol=1e-4)
    shift = projected[:, 0] - pred.checkpoint.preprocessing.grid.centers()[:, 0]
    assert shift.min() > 6.0
    for img, c in zip(imgs.numpy(), projected, strict=True):
        assert math.dist(_square_centre(img), tuple(c)) <= 1.0


def test_missing_or_corrupt_checkpoint_says_what_and_what_next(
    tmp_path: Path, calib: Calibration
) -> None:
    with pytest.raises(CheckpointError, match="not found") as err:
        ModelPredictor(tmp_path / "absent.pt", calib)
    assert isinstance(err.value, GrainctlError)
    assert "absent.pt" in str(err.value) and "grainctl-model train" in str(err.value)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00not a checkpoint" * 10)
    with pytest.raises(CheckpointError, match=r"bad\.pt"):
        ModelPredictor(bad, calib)


def test_perception_settings_other_than_the_models_are_refused(calib: Calibration) -> None:
    cfg = dataclasses.replace(calib.config, near_mm=540.0)
    with pytest.raises(PolicyError, match="near_mm"):
        ModelPredictor(SMALL, dataclasses.replace(calib, config=cfg))


@pytest.fixture(scope="module")
def vector_ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    cfg = preset("small-vector")
    model = build_model(cfg)
    torch.nn.init.normal_(model.head.fc2.weight, std=0.05)  # type: ignore[union-attr,arg-type]
    ck = Checkpoint(cfg, model.state_dict(), Preprocessing(), preset="small-vector")
    return save_checkpoint(tmp_path_factory.mktemp("vec") / "vector.pt", ck)


def test_vector_model_gets_the_action_centres(
    vector_ckpt: Path,
    calib: Calibration,
    obs2: Observation,
    spy: list[tuple[torch.Tensor, ...]],
) -> None:
    pred = ModelPredictor(vector_ckpt, calib)
    assert pred.action_input == "vector"
    out = pred.predict(obs2, obs2.centres_cm(), _grid(calib))
    np.testing.assert_allclose(spy[0][3].numpy(), pred.checkpoint.preprocessing.grid.centers())
    assert all(np.isfinite(p).all() for p in out.values())
    pol = make_policy("vector", pred)
    assert isinstance(pol, GreedyPolicy) and pol.name == "vector"
    with pytest.raises(ValueError, match="image actions"):
        make_policy("grain", pred)


def test_grain_on_the_model_decides_with_predictions_for_every_obstacle(
    predictor: ModelPredictor, calib: Calibration, obs2: Observation
) -> None:
    positions = obs2.centres_cm()
    targets = {i: (p[0], p[1] + 12.0) for i, p in positions.items()}
    inp = DecisionInput(positions, targets, _grid(calib), obs=obs2)
    for method in ("grain", "grain-plus"):
        d = make_policy(method, predictor).decide(inp)
        assert len(d.scores) == 15 and d.predictions is not None
        assert set(d.predictions) == set(positions)
        doc = json.loads(json.dumps(d.to_json()))
        assert len(doc["predictions"][str(next(iter(positions)))]) == 15


def test_make_policy_methods_and_errors(predictor: ModelPredictor) -> None:
    assert METHODS == ("grain", "vector", "baseline", "grain-plus", "grain-plan")
    assert isinstance(make_policy("baseline"), BaselinePolicy)
    plan = make_policy("grain-plan", predictor)
    assert isinstance(plan, PlanPolicy) and plan.name == "grain-plan"
    assert isinstance(plan.outcomes, ModelOutcomes) and plan.outcomes.predictor is predictor
    assert isinstance(make_policy("grain-plus", predictor), GrainPlusPolicy)
    grain = make_policy("grain", predictor)
    assert isinstance(grain, GreedyPolicy) and grain.name == "grain"
    with pytest.raises(ValueError, match="'random'"):
        make_policy("random", predictor)
    with pytest.raises(ValueError, match="'grain' needs a predictor"):
        make_policy("grain")
    with pytest.raises(ValueError, match="vector actions"):
        make_policy("vector", predictor)
    with pytest.raises(ValueError, match="'oracle'"):  # the evaluation's own, never here
        make_policy("oracle", predictor)


def test_an_obstacle_perception_lost_is_still_predicted_and_masked(
    predictor: ModelPredictor,
    calib: Calibration,
    obs2: Observation,
    spy: list[tuple[torch.Tensor, ...]],
) -> None:
    a = obs2.obstacles[0]
    lost = (30.0, 45.0)  # not in the observation (its position held by the runner)
    out = predictor.predict(obs2, {a.id: (a.u_cm, a.v_cm), 99: lost}, _grid(calib))
    assert set(out) == {a.id, 99} and np.isfinite(out[99]).all()
    x = spy[0][0].numpy()
    assert x.shape[0] == 2
    # the other tracked obstacle is masked for `a` although it was not asked for
    bx, by = (round(c) for c in obs2.obstacles[1].model_xy)
    patch = x[0, 3:, by - 2 : by + 3, bx - 2 : bx + 3].reshape(3, -1)
    assert (patch == patch[:, :1]).all()


def test_the_model_runs_on_the_configured_threads_in_the_thread_that_predicts(
    calib: Calibration, obs2: Observation
) -> None:
    import threading

    main_threads = torch.get_num_threads()
    want = 1 if main_threads != 1 else 2
    pred = ModelPredictor(SMALL, calib, threads=want)
    seen: list[int] = []
    worker = threading.Thread(
        target=lambda: (
            pred.predict(obs2, obs2.centres_cm(), _grid(calib)),
            seen.append(torch.get_num_threads()),
        )
    )
    worker.start()
    worker.join()
    assert seen == [want]
    assert torch.get_num_threads() == main_threads  # torch counts threads per thread
    torch.set_num_threads(main_threads)  # and keeps the last count for new threads
    with pytest.raises(ValueError, match="threads"):
        ModelPredictor(SMALL, calib, threads=0)


def test_each_ensemble_member_of_a_point_model_gives_one_joint_outcome(
    predictor: ModelPredictor, calib: Calibration, obs2: Observation
) -> None:
    cands = _grid(calib)
    positions = obs2.centres_cm()
    members = predictor.predict_samples(obs2, positions, cands)
    mean = predictor.predict(obs2, positions, cands)
    n = getattr(predictor.checkpoint.config, "size", 1)
    assert n == 3  # the shipped model: an ensemble of three
    for ident, samples in members.items():
        assert samples.shape == (15, n, 2) and np.isfinite(samples).all()
        # the mean is taken in the model's frame, nearly affine to the slope's here
        np.testing.assert_allclose(samples.mean(1), mean[ident], atol=0.02)
        assert samples.std(1).max() > 1e-3  # the members differ


def test_a_tail_model_s_samples_carry_their_levels_weights(
    tmp_path: Path, calib: Calibration, obs2: Observation
) -> None:
    from grainctl.model import TAIL_QUANTILE_LEVELS, EnsembleConfig

    torch.manual_seed(0)
    cfg = EnsembleConfig(member=preset("small-tail"), size=2)
    model = build_model(cfg)
    ck = Checkpoint(cfg, model.state_dict(), Preprocessing(), preset="small-tail")
    pred = ModelPredictor(save_checkpoint(tmp_path / "tail.pt", ck), calib)
    cands = _grid(calib)
    samples = pred.predict_samples(obs2, obs2.centres_cm(), cands)
    w = pred.sample_weights()
    n = len(TAIL_QUANTILE_LEVELS)
    assert w.shape == (2 * n,) and w.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(w[:n], [0.1, 0.1, 0.1, 0.1, 0.0675, 0.02375, 0.00875])
    for s in samples.values():
        assert s.shape == (len(cands), 2 * n, 2)
        for m in range(2):
            own = s[:, m * n : (m + 1) * n]  # (A, L, 2) one member's samples
            assert (np.diff(own[:, :, 1], axis=1) >= 0).all()  # downhill: level by level
            # the tail levels take the median across (sample 2 is the median both ways)
            np.testing.assert_allclose(own[:, 5:, 0], own[:, 2:3, 0].repeat(2, 1))
            assert len({round(float(u), 6) for u in own[0, :5, 0]}) > 1  # the core spreads


def test_the_hardware_planner_s_shipped_model_gives_its_scaled_quantiles_as_samples(
    calib: Calibration, obs2: Observation
) -> None:
    from grainctl.policy.methods import SHIPPED_FOR

    path = SHIPPED_MODELS[SHIPPED_FOR["hardware"]["plan"]]
    pred = ModelPredictor(path, calib)
    ck = pred.checkpoint
    fitted = ck.metrics["level_scale"]
    assert ck.metrics["level_scale_from"] == "validation" and fitted != [1.0, 1.0]
    for j in range(3):
        assert ck.state_dict[f"members.{j}.level_scale"].tolist() == pytest.approx(fitted)
    cands = _grid(calib)
    samples = pred.predict_samples(obs2, obs2.centres_cm(), cands)
    w = pred.sample_weights()
    assert w.shape == (15,) and w.sum() == pytest.approx(1.0)
    for s in samples.values():
        assert s.shape == (len(cands), 15, 2) and np.isfinite(s).all()
        for m in range(3):  # each member's five levels rise downhill
            assert (np.diff(s[:, 5 * m : 5 * m + 5, 1], axis=1) >= 0).all()
