"""The slope view (``/api/camera/slope.png``) and a trial's media (``/media``, the video
of its slope views, and ``/plot.png``, its trajectory plot) on the simulated rig."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from grainctl import trial_media
from tests.grainctl.api.support import AUTH, wait_trial_end

M = {"kind": "manipulate", "task": "single", "method": "baseline"}


def _png(body: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return img


def _frames(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        out.append(f)
    cap.release()
    return out


@pytest.fixture(scope="module")
def ran(tmp_path_factory: pytest.TempPathFactory) -> tuple[TestClient, int, dict]:
    """A daemon that ran one short manipulation trial (shared: trials take seconds)."""
    from grainctl.api import create_app
    from tests.grainctl.api.support import TOKEN, sim_settings

    app = create_app(
        sim_settings(),
        token=TOKEN,
        data_dir=tmp_path_factory.mktemp("slope"),
        preload_model=False,
    )
    client = TestClient(app)
    client.__enter__()
    r = client.post("/api/trials", json={**M, "max_steps": 2, "seed": 5}, headers=AUTH)
    assert r.status_code == 201, r.text
    trial = wait_trial_end(client, r.json()["id"])
    assert trial["status"] == "completed"
    yield client, trial["id"], trial
    client.__exit__(None, None, None)


def test_the_slope_view_is_a_png_of_the_tank_at_the_geometry_scale(
    ran: tuple[TestClient, int, dict],
) -> None:
    client, _, _ = ran
    r = client.get("/api/camera/slope.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = _png(r.content)
    geo = client.get("/api/camera/geometry").json()["slope_view"]
    assert img.shape == (geo["height"], geo["width"], 3)
    tank = client.get("/api/camera/geometry").json()["tank_cm"]
    assert geo["width"] == round(tank[0] * geo["px_per_cm"])
    h = np.array(geo["slope_to_pixel"])
    assert np.allclose(h @ [10.0, 20.0, 1.0], [10 * geo["px_per_cm"], 20 * geo["px_per_cm"], 1])
    # the heights are drawn: the picture is not one flat colour
    assert img.std() > 5


def test_an_ended_trials_drawings_are_cleared_for_the_next_one(
    ran: tuple[TestClient, int, dict],
) -> None:
    client, _, trial = ran
    assert trial["targets"]  # the trial had a target, drawn while it ran
    st = client.get("/api/status").json()
    assert st["state"] == "idle" and st["targets"] == [] and st["predicted"] == []


def test_the_slope_view_is_503_without_a_frame(ran: tuple[TestClient, int, dict]) -> None:
    client, _, _ = ran
    camera = client.app.state.daemon.rig.camera  # type: ignore[attr-defined]
    saved = camera.latest
    camera.latest = lambda: None
    try:
        r = client.get("/api/camera/slope.png")
        assert r.status_code == 503 and "frame" in r.json()["detail"]
    finally:
        camera.latest = saved


def test_a_trials_media_is_a_video_of_its_steps(ran: tuple[TestClient, int, dict]) -> None:
    client, trial_id, trial = ran
    r = client.get(f"/api/trials/{trial_id}/media")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] in ("video/mp4", "image/gif")
    assert f"trial-{trial_id}-" in r.headers["content-disposition"]
    ext = ".mp4" if r.headers["content-type"] == "video/mp4" else ".gif"
    daemon = client.app.state.daemon  # type: ignore[attr-defined]
    path = daemon.data_dir / "media" / f"trial-{trial_id}-{len(trial['steps'])}{ext}"
    assert path.read_bytes() == r.content  # cached beside the store
    frames = _frames(path)
    assert len(frames) == len(trial["steps"])
    assert frames[0].shape[1] == client.get("/api/camera/geometry").json()["slope_view"]["width"]
    # a second request is the cached file, not a rebuild
    mtime = path.stat().st_mtime_ns
    assert client.get(f"/api/trials/{trial_id}/media").content == r.content
    assert path.stat().st_mtime_ns == mtime


def test_media_falls_back_to_a_gif_without_a_video_codec(
    ran: tuple[TestClient, int, dict], monkeypatch: pytest.MonkeyPatch
) -> None:
    client, trial_id, trial = ran
    daemon = client.app.state.daemon  # type: ignore[attr-defined]
    for old in (daemon.data_dir / "media").glob("*"):
        old.unlink()  # the cache is disposable
    monkeypatch.setattr(trial_media, "VIDEO_CODECS", ())
    r = client.get(f"/api/trials/{trial_id}/media")
    assert r.status_code == 200 and r.headers["content-type"] == "image/gif"
    assert r.content[:6] == b"GIF89a"
    ok, frames = cv2.imdecodemulti(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert ok and len(frames) == len(trial["steps"])


def test_the_trajectory_plot_is_a_captioned_slope_view(ran: tuple[TestClient, int, dict]) -> None:
    client, trial_id, _ = ran
    r = client.get(f"/api/trials/{trial_id}/plot.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    geo = client.get("/api/camera/geometry").json()["slope_view"]
    img = _png(r.content)
    assert img.shape[1] == geo["width"] and img.shape[0] > geo["height"]


def test_media_of_unknown_or_empty_trials_is_404_and_changes_nothing(
    ran: tuple[TestClient, int, dict],
) -> None:
    client, _, _ = ran
    daemon = client.app.state.daemon  # type: ignore[attr-defined]
    before = sorted(p.name for p in (daemon.data_dir / "media").glob("*"))
    for path in ("/api/trials/99999/media", "/api/trials/99999/plot.png"):
        r = client.get(path)
        assert r.status_code == 404 and "not found" in r.json()["detail"]
    empty = daemon.store.create_trial("collect", "random").id
    daemon.store.set_status(empty, "aborted", reason="test")
    for path in (f"/api/trials/{empty}/media", f"/api/trials/{empty}/plot.png"):
        r = client.get(path)
        assert r.status_code == 404 and "no recorded steps" in r.json()["detail"]
    assert client.get("/api/trials/0/media").status_code == 422
    assert sorted(p.name for p in (daemon.data_dir / "media").glob("*")) == before


def test_the_new_endpoints_are_in_the_schema(ran: tuple[TestClient, int, dict]) -> None:
    client, _, _ = ran
    paths = client.get("/openapi.json").json()["paths"]
    assert "get" in paths["/api/camera/slope.png"]
    assert "get" in paths["/api/trials/{trial_id}/media"]
    assert "get" in paths["/api/trials/{trial_id}/plot.png"]
