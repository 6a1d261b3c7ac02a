"""The soak on loopback, shortened: pollers and event subscribers while simulated trials
run back to back; no step may be lost and the server's memory stays bounded."""

from __future__ import annotations

import pytest

from bench import soak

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
