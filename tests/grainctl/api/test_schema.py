"""Generated requests (schemathesis, from the daemon's own OpenAPI) against a live daemon
on the simulated rig: no request may get a server error, authorized or not."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import requests

schemathesis = pytest.importorskip("schemathesis")

from hypothesis import HealthCheck, given, settings  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402

from grainctl.api import create_app  # noqa: E402
from grainctl.api.auth import FailedAuthLimiter  # noqa: E402
from tests.grainctl.api.support import AUTH, TOKEN, live_server, sim_settings  # noqa: E402

MAX_EXAMPLES = 20  # per operation
# an endless event stream: its requests are checked by hand below
STREAMING = {"/api/events"}


def _schema() -> Any:
    app = create_app(sim_settings(), token=TOKEN, data_dir="/nonexistent", preload_model=False)
    return schemathesis.openapi.from_dict(app.openapi())


def _fuzz(op: Any, url: str, session: requests.Session, codes: set[int]) -> None:
    """MAX_EXAMPLES generated cases of ``op``, each sent with the token and without."""

    @settings(
        max_examples=MAX_EXAMPLES,
        deadline=None,
        database=None,
        derandomize=True,
        suppress_health_check=list(HealthCheck),
    )
    @given(case=op.as_strategy())
    def run(case: Any) -> None:
        for headers in (AUTH, None):
            response = case.call_and_validate(
                base_url=url,
                session=session,
                headers=headers,
                checks=[not_a_server_error],
                timeout=20,
            )
            codes.add(response.status_code)

    run()


SCHEMA = _schema()
OPERATIONS = {
    f"{op.method.upper()} {op.path}": op
    for op in (r.ok() for r in SCHEMA.get_all_operations())
    if op.path not in STREAMING
}
# Server errors found and not fixed yet (see docs/RELIABILITY.md, "Known gaps").
KNOWN_500: dict[str, str] = {}


def test_every_endpoint_is_in_the_schema() -> None:
    assert set(OPERATIONS) >= {
        "GET /api/health", "GET /api/status", "POST /api/estop", "POST /api/reset",
        "GET /api/trials", "POST /api/trials", "GET /api/trials/{trial_id}",
        "POST /api/trials/{trial_id}/abort", "POST /api/trials/{trial_id}/continue",
        "GET /api/camera/depth.png", "GET /api/camera/geometry",
    }  # fmt: skip


@pytest.mark.timeout(180)
def test_generated_requests_never_get_a_server_error(tmp_path: Path) -> None:
    """Every operation, MAX_EXAMPLES cases each, with and without the token."""
    failed: dict[str, str] = {}
    seen: dict[str, set[int]] = {}
    with live_server(sim_settings(), tmp_path) as server, requests.Session() as session:
        # every case is also tried without the token: no lock-out here (test_abuse.py)
        server.server.config.app.state.auth_limiter = FailedAuthLimiter(max_failures=10**9)
        for name, op in OPERATIONS.items():
            codes = seen.setdefault(name, set())
            try:
                _fuzz(op, server.url, session, codes)
            except Exception as err:  # schemathesis' failure report, with a curl line
                failed[name] = str(err)[:2000]
        # the event stream answers
        with session.get(f"{server.url}/api/events", stream=True, timeout=10) as r:
            assert r.status_code == 200
            assert r.headers["content-type"].startswith("text/event-stream")
            assert next(r.iter_content(chunk_size=None))
        status = session.get(f"{server.url}/api/status", timeout=10).json()
        assert status["state"] in ("idle", "running", "awaiting_reset", "fault", "estopped")
    assert set(failed) <= set(KNOWN_500), {k: v for k, v in failed.items() if k not in KNOWN_500}
    for name, codes in seen.items():
        if name.startswith("POST"):
            assert 401 in codes, (name, codes)  # refused without the token


@pytest.mark.timeout(60)
def test_ids_and_offsets_beyond_64_bits_are_client_errors(tmp_path: Path) -> None:
    huge = 2**70
    with live_server(sim_settings(), tmp_path) as server, requests.Session() as session:
        codes = [
            session.get(f"{server.url}/api/trials/{huge}", timeout=10).status_code,
            session.get(f"{server.url}/api/trials?offset={huge}", timeout=10).status_code,
        ]
    assert all(400 <= c < 500 for c in codes), codes
