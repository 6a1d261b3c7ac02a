"""The dashboard's slope view and trial page in headless Chromium (Debian's
``/usr/bin/chromium`` through Playwright, as :mod:`test_dashboard`): the slope tab is
shown first, a click on it places a target at the slope cm under the pointer, the camera
tab is the second, and a trial's page shows its steps, its plot and its video."""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.grainctl.api.browser import launch, needs_chromium, sync_api
from tests.grainctl.api.support import TOKEN, live_server, sim_settings
from tests.grainctl.api.test_dashboard import _explain, _placed

pytestmark = needs_chromium

logger = logging.getLogger(__name__)


def _click_slope_cm(page: Any, view: dict[str, Any], x_cm: float, y_cm: float) -> None:
    """Click the slope view where slope point (x_cm, y_cm) is drawn."""
    box = page.locator("#slope").bounding_box()
    assert box is not None and box["width"] > 0
    k = view["px_per_cm"]
    page.mouse.click(
        box["x"] + x_cm * k * box["width"] / view["width"],
        box["y"] + y_cm * k * box["height"] / view["height"],
    )


def test_the_slope_view_places_targets_and_a_trials_page_shows_its_media(
    tmp_path: Path,
) -> None:
    with sync_api.sync_playwright() as pw:
        browser = launch(pw, tmp_path)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 1400})
            page.set_default_timeout(15_000)
            with (
                live_server(sim_settings(), tmp_path / "data") as server,
                httpx.Client(base_url=server.url, timeout=30.0) as http,
            ):
                try:
                    trial_id, target = _scenario(page, http, server.url)
                finally:
                    page.close()
                trial = http.get(f"/api/trials/{trial_id}").json()
                (goal,) = trial["targets"][0]
                assert goal == pytest.approx(list(target), abs=0.2)
        finally:
            browser.close()


def _scenario(page: Any, http: httpx.Client, url: str) -> tuple[int, tuple[float, float]]:
    """:func:`_drive`, what the daemon and the page said when an expectation failed."""
    try:
        return _drive(page, http, url)
    except (AssertionError, sync_api.Error) as err:
        raise _explain(err, page, http) from None


def _drive(page: Any, http: httpx.Client, url: str) -> tuple[int, tuple[float, float]]:
    expect = sync_api.expect
    geometry = http.get("/api/camera/geometry").json()
    view = geometry["slope_view"]
    # a target on the last row of the action grid, inside the workspace
    g = geometry["grid"][12]
    target = (g["x_cm"] + 0.7, g["y_cm"] - 0.4)
    page.goto(url + "/")
    expect(page.locator("#state")).to_have_text("idle", timeout=10_000)
    # the slope tab is the one shown, its picture the rectified tank
    expect(page.locator("#slope-view")).to_be_visible()
    expect(page.locator("#view")).to_be_hidden()
    expect(page.locator("#tab-slope")).to_have_attribute("aria-selected", "true")
    page.wait_for_function(
        f"document.getElementById('slope').naturalWidth === {view['width']}", timeout=20_000
    )
    page.fill("#token", TOKEN)
    page.click("#token-form button[type=submit]")

    _click_slope_cm(page, view, *target)
    (placed,) = _placed(page)
    assert placed[0] == "target"
    assert placed[1:] == pytest.approx(target, abs=0.2)
    expect(page.locator("#slope-overlay rect.target")).to_have_count(1)

    # the camera view is the second tab; back to the slope
    page.click("#tab-camera")
    expect(page.locator("#view")).to_be_visible()
    expect(page.locator("#slope-view")).to_be_hidden()
    page.wait_for_function("document.getElementById('depth').naturalWidth === 640")
    expect(page.locator("#overlay rect.target")).to_have_count(1)  # the same target
    page.click("#tab-slope")
    expect(page.locator("#slope-view")).to_be_visible()

    page.select_option("#kind", "manipulate")
    page.select_option("#method", "baseline")
    page.select_option("#task", "single")
    page.fill("#max-steps", "2")
    page.fill("#seed", "4")
    page.click("#start")
    expect(page.locator("#message")).to_contain_text(re.compile(r"trial \d+ started"))
    trial_id = int(re.findall(r"\d+", page.inner_text("#message"))[0])
    # the placed target is no longer drawn over the view once the trial has it
    expect(page.locator("#slope-overlay rect.target")).to_have_count(0)
    row = page.locator(f"#history tr[data-trial='{trial_id}']")
    expect(row.locator("td").nth(4)).to_have_text("completed", timeout=60_000)

    # the trial's page: its steps, its trajectory plot, its video
    row.click()
    expect(page.locator("#trial-detail")).to_be_visible()
    expect(page.locator("#detail-title")).to_have_text(f"Trial {trial_id}")
    n_steps = len(http.get(f"/api/trials/{trial_id}").json()["steps"])
    expect(page.locator("#detail-steps tr")).to_have_count(n_steps)
    expect(page.locator("#detail-steps tr").last.locator("td").nth(1)).to_have_text("final")
    page.wait_for_function(
        f"document.getElementById('detail-plot').naturalWidth === {view['width']}",
        timeout=20_000,
    )
    href = page.get_attribute("#detail-media", "href")
    assert href == f"/api/trials/{trial_id}/media"
    media = http.get(href)
    assert media.status_code == 200
    assert media.headers["content-type"] in ("video/mp4", "image/gif")
    return trial_id, target
