"""The dashboard's history filter row and its CSV export link, in headless Chromium
(Debian's ``/usr/bin/chromium`` driven by Playwright, as in test_dashboard.py)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import httpx

from tests.grainctl.api.browser import launch, needs_chromium, sync_api
from tests.grainctl.api.support import live_server, sim_settings

pytestmark = needs_chromium


def test_history_filter_row_filters_the_table_and_the_export(tmp_path: Path) -> None:
    expect = sync_api.expect
    with sync_api.sync_playwright() as pw:
        browser = launch(pw, tmp_path)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 1000})
            page.set_default_timeout(15_000)
            with live_server(sim_settings(), tmp_path / "data") as server:
                store = server.server.config.app.state.daemon.store
                a = store.create_trial("manipulate", "grain", task="single").id
                b = store.create_trial("manipulate", "baseline", task="single").id
                store.set_status(a, "aborted", reason="test")
                store.set_status(b, "completed", success=True)
                try:
                    page.goto(server.url + "/")
                    rows = page.locator("#history tr")
                    expect(rows).to_have_count(2)
                    page.select_option("#filter-status", "aborted")
                    expect(rows).to_have_count(1)
                    expect(page.locator(f"#history tr[data-trial='{a}']")).to_have_count(1)
                    page.fill("#filter-method", "baseline")
                    page.press("#filter-method", "Enter")
                    expect(rows).to_have_count(0)
                    page.fill("#filter-method", "")
                    page.select_option("#filter-status", "completed")
                    expect(page.locator(f"#history tr[data-trial='{b}']")).to_have_count(1)
                    href = page.get_attribute("#export-csv", "href")
                finally:
                    page.close()
                assert href is not None and "status=completed" in href
                text = httpx.get(server.url + href, timeout=10.0).text
                assert [int(r["id"]) for r in csv.DictReader(io.StringIO(text))] == [b]
        finally:
            browser.close()
