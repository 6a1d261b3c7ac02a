"""``grainctl record`` of the simulated camera, replayed by ``grainctl serve`` with
``camera.playback``: calibrated from a recording, a trial runs on one and ends by its
own rules; the end of a recording ends a trial ``aborted``, not in a fault."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tests.grainctl.served import ROOT, Served

TOKEN = "playback-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SIM = "[sim]\nspeedup = 20.0\n[gantry]\nfeed_mm_min = 6000.0\n"
OBSTACLE = (30.0, 25.0)  # cm on the slope
TARGET = (30.0, 37.5)


def grainctl(*args: str, stdin: str = "", timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "grainctl.cli", *args],
        cwd=ROOT,
        input=stdin,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def config(tmp: Path, name: str, camera: str = "") -> Path:
    path = tmp / name
    path.write_text(SIM + (f"[camera]\n{camera}" if camera else ""))
    return path


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """An empty slope (to calibrate from), and the slope with one obstacle."""
    tmp = tmp_path_factory.mktemp("playback")
    plain = config(tmp, "sim.toml")
    out = {"empty": tmp / "empty.db3", "scene": tmp / "scene.db3", "dir": tmp}
    r = grainctl("record", "--config", str(plain), "--out", str(out["empty"]), "--seconds", "1.5")
    assert r.returncode == 0, r.stderr
    assert "recording empty.db3" in r.stderr  # progress
    u, v = OBSTACLE
    r = grainctl(
        "record", "--config", str(plain), "--out", str(out["scene"]), "--seconds", "2",
        "--obstacle", f"hemisphere:{u}:{v}",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    # calibrated from the empty slope's recording, as on a rig (Enter: the slope is clear)
    cal = config(tmp, "cal.toml", f'playback = "{out["empty"]}"\nplayback_loop = true\n')
    r = grainctl("calibrate", "--config", str(cal), "--out", str(tmp / "data"), stdin="\n")
    assert r.returncode == 0, r.stderr
    assert (tmp / "data" / "calibration.json").is_file()
    return out


@pytest.fixture
def serve(recordings: dict[str, Path]) -> Iterator[Callable[[str], Served]]:
    started: list[Served] = []
    tmp = recordings["dir"]

    def start(camera: str) -> Served:
        cfg = config(tmp, f"serve{len(started)}.toml", camera)
        s = Served(cfg, tmp / "data", tmp / "serve.log", TOKEN)
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop()


def _trial(served: Served) -> int:
    body = {
        "kind": "manipulate",
        "task": "single",
        "method": "baseline",
        "max_steps": 8,
        "seed": 1,
        "targets": [{"x_cm": TARGET[0], "y_cm": TARGET[1]}],
    }
    r = served.http.post("/api/trials", json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    return int(r.json()["id"])


@pytest.mark.timeout(420)
def test_a_trial_runs_on_a_looped_recording_and_ends_by_its_own_rules(
    recordings: dict[str, Path], serve: Callable[[str], Served]
) -> None:
    s = serve(f'playback = "{recordings["scene"]}"\nplayback_loop = true\n')
    status = s.wait("/api/status", lambda d: d["state"] == "idle" and d["calibrated"])
    camera = status["devices"]["camera"]
    assert camera["playback"] == str(recordings["scene"])
    assert camera["state"] == "streaming"
    assert camera["dropped_frames"] >= 0 and camera["frame_gaps"] >= 0
    trial_id = _trial(s)
    done = s.wait(f"/api/trials/{trial_id}", lambda t: t["status"] != "running", timeout=240)
    # the recorded obstacle never moves: the trial stops by rule (ii), not in a fault
    assert done["status"] == "completed", done
    assert done["reason"] in ("still", "no_action"), done
    assert len(done["steps"]) >= 2
    after = s.http.get("/api/status").json()
    assert after["state"] == "idle", after
    assert after["devices"]["camera"]["frames"] > camera["frames"]


@pytest.mark.timeout(420)
def test_the_end_of_a_recording_ends_the_trial_aborted(
    recordings: dict[str, Path], serve: Callable[[str], Served]
) -> None:
    s = serve(f'playback = "{recordings["scene"]}"\n')
    s.wait("/api/status", lambda d: d["state"] == "idle" and d["calibrated"])
    trial_id = _trial(s)
    done = s.wait(f"/api/trials/{trial_id}", lambda t: t["status"] != "running", timeout=240)
    assert done["status"] == "aborted", done
    assert "recording ended" in done["reason"], done
    status = s.wait("/api/status", lambda d: d["trial"] is None)
    # an event: no fault latched, the rig is idle, the camera says why nothing comes
    assert status["state"] == "idle", status
    assert status["devices"]["camera"]["state"] == "ended"
    assert status["devices"]["camera"]["fault"] is None


def test_record_refuses_bad_arguments(tmp_path: Path) -> None:
    cfg = config(tmp_path, "sim.toml")
    for args, says in [
        (["--out", str(tmp_path / "x.bag"), "--seconds", "1"], "records .db3 files only"),
        (["--out", str(tmp_path / "x.db3"), "--seconds", "0"], "--seconds must be in"),
        (["--out", str(tmp_path / "no" / "x.db3"), "--seconds", "1"], "no folder"),
        (["--out", str(cfg.with_suffix(".db3")), "--seconds", "1", "--obstacle", "cone:1:2"],
         "unknown kind"),
    ]:  # fmt: skip
        r = grainctl("record", "--config", str(cfg), *args)
        assert r.returncode == 2, (args, r.stderr)
        assert says in r.stderr, (args, r.stderr)
    existing = tmp_path / "x.db3"
    existing.write_bytes(b"")
    r = grainctl("record", "--config", str(cfg), "--out", str(existing), "--seconds", "1")
    assert r.returncode == 2 and "exists" in r.stderr, r.stderr
