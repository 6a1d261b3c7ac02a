"""Abuse of the API: failed authentication is rate-limited per address, CORS preflights
from unknown origins are refused, and oversized bodies and floods of bad requests are
answered without disturbing a running trial."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from grainctl.api import create_app
from grainctl.api.auth import FailedAuthLimiter
from tests.grainctl.api.support import AUTH, TOKEN, sim_settings, wait_trial_end
from tests.grainctl.reliability_helpers import lab

BAD = {"Authorization": "Bearer wrong-token"}
PREFLIGHT = {"Access-Control-Request-Method": "POST"}
MAX_STEPS = 30
TRIAL = {"kind": "collect", "method": "vary_both", "max_steps": MAX_STEPS, "seed": 1}


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_limiter_blocks_after_max_failures_until_the_window_closes() -> None:
    clock = FakeClock()
    lim = FailedAuthLimiter(max_failures=3, window_s=60.0, clock=clock)
    for _ in range(2):
        lim.failed("a")
    assert lim.retry_after("a") == 0.0
    lim.failed("a")
    clock.t += 10.0
    assert lim.retry_after("a") == pytest.approx(50.0)
    assert lim.retry_after("b") == 0.0
    clock.t += 50.0
    assert lim.retry_after("a") == 0.0
    # a new window: one failure is not enough
    lim.failed("a")
    assert lim.retry_after("a") == 0.0


def test_limiter_tracks_a_bounded_number_of_addresses() -> None:
    clock = FakeClock()
    lim = FailedAuthLimiter(max_failures=2, window_s=60.0, max_clients=8, clock=clock)
    lim.failed("victim")
    lim.failed("victim")
    for i in range(1000):
        lim.failed(f"10.0.{i // 256}.{i % 256}")
    assert len(lim) <= 8


def test_failed_authentication_is_rate_limited_per_address(tmp_path: Path) -> None:
    app = create_app(sim_settings(), token=TOKEN, data_dir=tmp_path, preload_model=False)
    clock = FakeClock()
    limiter = FailedAuthLimiter(max_failures=10, window_s=60.0, clock=clock)
    app.state.auth_limiter = limiter
    # not entered: the lifespan (and so the daemon) is the attacker client's
    other = TestClient(app, raise_server_exceptions=False, client=("192.0.2.7", 5000))
    with TestClient(app, raise_server_exceptions=False) as attacker:
        # successful requests neither count nor are refused
        for _ in range(15):
            assert attacker.post("/api/reset", headers=AUTH).status_code != 401
        codes = [attacker.post("/api/estop", headers=BAD).status_code for _ in range(10)]
        assert codes == [401] * 10
        r = attacker.post("/api/estop", headers=BAD)
        assert r.status_code == 429
        assert 1 <= int(r.headers["Retry-After"]) <= 60
        # blocked: wrong tokens are refused unchecked; the right one is always accepted
        assert attacker.post("/api/estop", headers=BAD).status_code == 429
        assert attacker.post("/api/estop", headers=AUTH).status_code == 200
        assert attacker.post("/api/reset", headers=AUTH).status_code == 200
        # reads need no token and still answer
        assert attacker.get("/api/status").status_code == 200
        # another address is unaffected
        assert other.post("/api/estop", headers=BAD).status_code == 401
        clock.t += 61.0
        assert attacker.post("/api/reset", headers=AUTH).status_code == 200
        assert attacker.post("/api/estop", headers=BAD).status_code == 401


def _preflight(client: TestClient, origin: str) -> dict[str, str]:
    r = client.options("/api/trials", headers={"Origin": origin, **PREFLIGHT})
    return {k.lower(): v for k, v in r.headers.items()}


def test_cors_is_off_by_default(tmp_path: Path) -> None:
    app = create_app(sim_settings(), token=TOKEN, data_dir=tmp_path, preload_model=False)
    with TestClient(app, raise_server_exceptions=False) as client:
        assert "access-control-allow-origin" not in _preflight(client, "http://evil.example")
        r = client.get("/api/status", headers={"Origin": "http://evil.example"})
        assert "access-control-allow-origin" not in {k.lower() for k in r.headers}


def test_cors_allows_only_the_listed_origins(tmp_path: Path) -> None:
    settings = sim_settings(api={"cors_origins": ["http://lab.example"]})
    app = create_app(settings, token=TOKEN, data_dir=tmp_path, preload_model=False)
    with TestClient(app, raise_server_exceptions=False) as client:
        assert "access-control-allow-origin" not in _preflight(client, "http://evil.example")
        allowed = _preflight(client, "http://lab.example")
        assert allowed["access-control-allow-origin"] == "http://lab.example"
        assert "POST" in allowed["access-control-allow-methods"]


@pytest.mark.timeout(60)
def test_oversized_bodies_and_floods_do_not_disturb_a_running_trial(tmp_path: Path) -> None:
    with lab(tmp_path) as rig:
        trial_id = rig.start_trial(TRIAL)
        rig.wait(f"/api/trials/{trial_id}", lambda t: t["n_steps"] >= 1)
        big = b'{"kind": "collect", "method": "' + b"x" * (1 << 20) + b'"}'
        r = rig.client.post(
            "/api/trials", content=big, headers={**AUTH, "Content-Type": "application/json"}
        )
        assert r.status_code == 413
        flood = [
            ("POST", "/api/trials", {"kind": "nope"}, AUTH),
            ("POST", "/api/trials", {"kind": "collect", "method": None, "max_steps": -1}, AUTH),
            ("POST", "/api/trials/999999/abort", None, BAD),
            ("POST", "/api/estop", None, None),
            ("GET", "/api/trials/0", None, None),
        ]
        codes: dict[int, int] = {}
        for i in range(200):
            method, path, body, headers = flood[i % len(flood)]
            resp = rig.client.request(method, path, json=body, headers=headers)
            codes[resp.status_code] = codes.get(resp.status_code, 0) + 1
        assert set(codes) <= {401, 409, 413, 422, 429}, codes
        assert codes.get(429, 0) > 0 and codes.get(422, 0) > 0, codes
        trial = wait_trial_end(rig.client, trial_id, timeout=40.0)
        assert trial["status"] == "completed", trial
        # every step recorded: contiguous indices, all of them in the store
        indices = [s["index"] for s in trial["steps"]]
        assert indices == list(range(len(indices)))
        assert len(indices) >= MAX_STEPS
        assert [s.index for s in rig.store.steps(trial_id)] == indices
        # the daemon still serves: no e-stop reached it, the state is sane
        status = rig.get("/api/status")
        assert status["state"] != "estopped", status
