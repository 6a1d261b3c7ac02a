"""The web dashboard in headless Chromium: Debian's ``/usr/bin/chromium`` driven by
Playwright (never a browser of Playwright's own), against the daemon on the simulated
rig served by uvicorn on a loopback port in this process."""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.grainctl.api.browser import launch, needs_chromium, sync_api
from tests.grainctl.api.support import TOKEN, live_server, sim_settings

pytestmark = needs_chromium

logger = logging.getLogger(__name__)

PLACED = re.compile(r"(target|obstacle) (\d+): \((-?[\d.]+), (-?[\d.]+)\) cm")


def _click_slope(page: Any, geometry: dict[str, Any], x_px: float, y_px: float) -> None:
    """Click the depth view at image pixel (x_px, y_px) of the camera frame."""
    box = page.locator("#depth").bounding_box()
    assert box is not None and box["width"] > 0
    page.mouse.click(
        box["x"] + x_px * box["width"] / geometry["width"],
        box["y"] + y_px * box["height"] / geometry["height"],
    )


def _to_pixel(geometry: dict[str, Any], x_cm: float, y_cm: float) -> tuple[float, float]:
    h = geometry["slope_to_pixel"]
    w = h[2][0] * x_cm + h[2][1] * y_cm + h[2][2]
    return (
        (h[0][0] * x_cm + h[0][1] * y_cm + h[0][2]) / w,
        (h[1][0] * x_cm + h[1][1] * y_cm + h[1][2]) / w,
    )


def _placed(page: Any) -> list[tuple[str, float, float]]:
    out = []
    for text in page.locator("#placed li").all_inner_texts():
        m = PLACED.search(text)
        assert m, text
        out.append((m.group(1), float(m.group(3)), float(m.group(4))))
    return out


def _explain(err: Exception, page: Any, http: httpx.Client) -> AssertionError:
    """What the daemon and the page said when an expectation failed."""
    st = http.get("/api/status").json()
    log = page.locator("#log li").all_inner_texts()
    return AssertionError(
        f"{err}\ndaemon: {st['state']} ({st['reason']}); last faults {st['last_fault']}"
        f"\npage log: {log[-8:]}\npage message: {page.inner_text('#message')!r}"
    )


def test_dashboard_places_a_target_runs_a_trial_and_estops(tmp_path: Path) -> None:
    # the browser starts first: its start-up is the heaviest moment of the test
    with sync_api.sync_playwright() as pw:
        browser = launch(pw, tmp_path)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 1000})
            page.set_default_timeout(15_000)
            with (
                live_server(sim_settings(), tmp_path / "data") as server,
                httpx.Client(base_url=server.url, timeout=10.0) as http,
            ):
                try:
                    trial_id, target, obstacle_cm = _scenario(page, http, server.url)
                finally:
                    page.close()  # its event stream ends before the server stops
                # what the page sent is what the daemon ran
                trial = http.get(f"/api/trials/{trial_id}").json()
                assert trial["status"] == "estopped"
                assert trial["method"] == "baseline" and trial["task"] == "single"
                (goal,) = trial["targets"][0]
                assert goal == pytest.approx([target["x_cm"], target["y_cm"]], abs=0.2)
                (start,) = trial["config"]["manipulate"]["placement"]
                assert start[0] == "hemisphere"
                assert start[1:] == pytest.approx(list(obstacle_cm), abs=0.2)
                assert len(trial["steps"]) >= 2
                assert http.get("/api/status").json()["state"] == "estopped"
        finally:
            browser.close()


def _scenario(
    page: Any, http: httpx.Client, url: str
) -> tuple[int, dict[str, Any], tuple[float, float]]:
    """:func:`_drive`, what the daemon and the page said when an expectation failed."""
    try:
        return _drive(page, http, url)
    except (AssertionError, sync_api.Error) as err:  # expect's, a click's
        raise _explain(err, page, http) from None


def _drive(
    page: Any, http: httpx.Client, url: str
) -> tuple[int, dict[str, Any], tuple[float, float]]:
    """Load the page, enter the token, place a target and an obstacle by clicking the
    view, start a trial, see its steps arrive, e-stop."""
    expect = sync_api.expect
    geometry = http.get("/api/camera/geometry").json()
    assert geometry["calibrated"]
    # the target on the last row of the action grid, the obstacle far uphill of it
    target = geometry["grid"][12]
    obstacle_cm = (target["x_cm"], target["y_cm"] - 24.0)
    page.goto(url + "/")
    expect(page.locator("#state")).to_have_text("idle", timeout=10_000)
    expect(page.locator("#devices tr")).to_have_count(3)  # gantry, leg0, camera
    page.click("#tab-camera")  # the slope view is the first tab (test_dashboard_slope.py)
    page.wait_for_function("document.getElementById('depth').naturalWidth === 640")
    page.wait_for_function("document.querySelectorAll('#overlay .grid').length > 0")
    # where targets may go, as trials check it; only the tasks this (gantry) rig runs
    expect(page.locator("#overlay polygon.workspace")).to_have_count(1)
    expect(page.locator("#task option[value=quadruped]")).to_have_count(0)
    expect(page.locator("#task option[value=single]")).to_have_count(1)

    # a wrong token is refused; the right one is kept for the tab
    page.fill("#token", "not-the-token")
    page.click("#token-form button[type=submit]")
    page.click("#start")
    expect(page.locator("#message")).to_contain_text("401 token rejected")
    page.fill("#token", TOKEN)
    page.click("#token-form button[type=submit]")

    _click_slope(page, geometry, target["px"], target["py"])
    page.check("input[name=place][value=obstacle]")
    _click_slope(page, geometry, *_to_pixel(geometry, *obstacle_cm))
    placed = _placed(page)
    assert [k for k, _, _ in placed] == ["target", "obstacle"]
    assert placed[0][1:] == pytest.approx((target["x_cm"], target["y_cm"]), abs=0.2)
    assert placed[1][1:] == pytest.approx(obstacle_cm, abs=0.2)
    expect(page.locator("#overlay rect.target")).to_have_count(1)

    page.select_option("#kind", "manipulate")
    page.select_option("#method", "baseline")
    page.select_option("#task", "single")
    page.fill("#max-steps", "40")
    page.fill("#seed", "3")
    page.click("#start")
    expect(page.locator("#message")).to_contain_text(re.compile(r"trial \d+ started"))
    trial_id = int(re.findall(r"\d+", page.inner_text("#message"))[0])

    # steps of this trial arrive over the event stream
    expect(page.locator("#log li.ev-step").nth(1)).to_contain_text(
        f"trial {trial_id} step 1:", timeout=30_000
    )
    expect(page.locator("#state")).to_have_text("running")
    expect(page.locator("#estop")).to_be_enabled()
    page.click("#estop")
    expect(page.locator("#state")).to_have_text("estopped", timeout=10_000)
    expect(page.locator("#reset")).to_be_enabled()
    row = page.locator(f"#history tr[data-trial='{trial_id}']")
    expect(row.locator("td").nth(4)).to_have_text("estopped", timeout=10_000)
    return trial_id, target, obstacle_cm
