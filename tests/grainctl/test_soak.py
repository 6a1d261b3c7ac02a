"""The soak on loopback, shortened: pollers and event subscribers while simulated trials
run back to back; no step may be lost and the server's memory stays bounded."""

from __future__ import annotations

import pytest

from bench import soak
from bench.soak import rss_growth_halves

SECONDS = 20.0
MAX_RSS_GROWTH_MB = 50.0


@pytest.mark.timeout(120)
def test_soak_drops_no_step_and_memory_stays_bounded() -> None:
    out = soak.run(seconds=SECONDS)
    assert out["trials_run"] >= 3, out
    assert out["steps_recorded"] >= out["trials_run"], out
    assert out["dropped_steps"] == 0, out
    assert out["poll_errors"] == 0, out
    # every poller got answers throughout (16 pollers at 10 Hz, minus slow answers)
    assert out["status_requests"] >= 0.25 * soak.POLLERS * soak.POLL_HZ * SECONDS, out
    assert out["rss_growth_mb"] < MAX_RSS_GROWTH_MB, out
    # the camera's longest gap is measured (tests/drivers/test_realsense.py for its sense)
    assert out["camera_max_gap_s"] > 0 and isinstance(out["control_loop_stalls"], int), out


def test_growth_halves_show_a_plateau() -> None:
    # warm-up of 3 trials, then 4 trials growing 2 MB each, then 4 flat
    samples = [100.0, 110.0, 120.0, 122.0, 124.0, 126.0, 128.0, 128.0, 128.0, 128.0, 128.0]
    first, second = rss_growth_halves(samples, warmup=3)
    assert first == pytest.approx(2.0)
    assert second == pytest.approx(0.0)
    steady = [float(i) for i in range(12)]
    assert rss_growth_halves(steady, warmup=3) == (pytest.approx(1.0), pytest.approx(1.0))
    assert rss_growth_halves([1.0, 2.0, 3.0, 4.0], warmup=3) == (None, pytest.approx(1.0))
