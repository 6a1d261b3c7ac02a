"""The dashboard's Queue panel in headless Chromium (Debian's ``/usr/bin/chromium``
driven by Playwright, as tests/grainctl/api/test_dashboard.py does): a batch queued from
the form, an entry removed and one moved, the e-stop during the queued batch holding the
queue until Clear fault, and the queue run to its end."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.grainctl.api.browser import launch, needs_chromium, sync_api
from tests.grainctl.api.support import TOKEN, live_server, sim_settings

pytestmark = needs_chromium


def _entries(page: Any, body: str) -> list[tuple[int, str]]:
    """(entry id, status) of the rows of ``#queue`` or ``#queue-done``."""
    out = []
    for tr in page.locator(f"#{body} tr").all():
        cells = tr.locator("td").all_inner_texts()
        out.append((int(cells[0]), cells[1]))
    return out


@pytest.mark.timeout(300)
def test_dashboard_queues_a_batch_and_an_estop_holds_it_until_clear_fault(
    tmp_path: Path,
) -> None:
    with sync_api.sync_playwright() as pw:
        browser = launch(pw, tmp_path)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 1400})
            page.set_default_timeout(20_000)
            with (
                live_server(sim_settings(), tmp_path / "data") as server,
                httpx.Client(base_url=server.url, timeout=10.0) as http,
            ):
                try:
                    _drive(page, server.url)
                except (AssertionError, sync_api.Error) as err:
                    st = http.get("/api/status").json()
                    raise AssertionError(
                        f"{err}\ndaemon: {st['state']} ({st['reason']}); queue {st['queue']}"
                        f"\npage message: {page.inner_text('#message')!r}"
                    ) from None
                finally:
                    page.close()  # its event stream ends before the server stops
                q = http.get("/api/queue").json()
                assert q["entries"] == [] and q["state"] == "empty"
                done = {e["id"]: e for e in q["done"]}
                assert done[3]["status"] == "estopped" and done[1]["status"] == "aborted"
                first = http.get(f"/api/trials/{done[3]['trial_id']}").json()
                assert first["kind"] == "collect" and done[3]["request"]["seed"] == 3
                assert first["status"] == "estopped"
        finally:
            browser.close()


def _drive(page: Any, url: str) -> None:
    expect = sync_api.expect
    page.goto(url + "/")
    expect(page.locator("#state")).to_have_text("idle", timeout=10_000)
    expect(page.locator("#queue-state")).to_have_text("empty")
    page.fill("#token", TOKEN)
    page.click("#token-form button[type=submit]")

    # paused first, so that the list can be changed before anything runs
    page.click("#queue-pause")
    expect(page.locator("#queue-state")).to_have_text("paused")
    expect(page.locator("#queue-resume")).to_be_enabled()
    page.select_option("#batch-kind", "collect")
    page.fill("#batch-methods", "")  # the plan group drawn
    page.fill("#batch-seeds", "1-3")
    page.fill("#batch-max-steps", "50")
    page.click("#batch-submit")
    expect(page.locator("#message")).to_contain_text("queued 3 trials")
    expect(page.locator("#queue tr")).to_have_count(3)
    assert _entries(page, "queue") == [(1, "pending"), (2, "pending"), (3, "pending")]
    # a refused batch: named, nothing queued
    page.fill("#batch-seeds", "one")
    page.click("#batch-submit")
    expect(page.locator("#message")).to_contain_text("422")
    expect(page.locator("#message")).to_contain_text("batch.seeds")
    expect(page.locator("#queue tr")).to_have_count(3)

    page.click("#queue tr[data-entry='2'] button:text('Remove')")
    expect(page.locator("#queue tr")).to_have_count(2)
    page.click("#queue tr[data-entry='3'] button:text('Run next')")
    expect(page.locator("#queue tr").first).to_have_attribute("data-entry", "3")
    assert _entries(page, "queue") == [(3, "pending"), (1, "pending")]

    page.click("#queue-resume")
    expect(page.locator("#queue-state")).to_have_text("running")
    running = page.locator("#queue tr[data-entry='3'] td").nth(1)
    expect(running).to_have_text("running")
    expect(page.locator("#state")).to_have_text("running")
    expect(page.locator("#log li.ev-step").first).to_be_visible(timeout=30_000)

    # the e-stop during the queued batch: the trial ends estopped, the queue is held
    page.click("#estop")
    expect(page.locator("#state")).to_have_text("estopped", timeout=10_000)
    expect(page.locator("#queue-state")).to_have_text("held")
    expect(page.locator("#queue-reason")).to_contain_text("reset")
    expect(page.locator("#queue-done tr[data-entry='3'] td").nth(1)).to_have_text("estopped")
    assert _entries(page, "queue") == [(1, "pending")]

    # Clear fault: the queue goes on with the next entry
    page.click("#reset")
    expect(page.locator("#queue tr[data-entry='1'] td").nth(1)).to_have_text("running")
    expect(page.locator("#queue-state")).to_have_text("running")
    expect(page.locator("#abort")).to_be_enabled()
    page.click("#abort")
    expect(page.locator("#queue-state")).to_have_text("empty")
    expect(page.locator("#queue tr")).to_have_count(0)
    assert _entries(page, "queue-done")[:2] == [(1, "aborted"), (3, "estopped")]
