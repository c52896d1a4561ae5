"""Fuzz the runs, model, identify and annotation operations of the OpenAPI schema: no 5xx.

A real server (``--plant arx``, its own database) holds two recorded runs; each operation gets
``EXAMPLES`` requests that follow the schema (positive) and as many that break it (negative),
from schemathesis. ``POST /api/identify`` is fuzzed with negative cases only: a valid request
runs a real experiment of up to 10 minutes (its valid path is tested in test_runs_api.py and
test_runs_e2e.py).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import httpx
from fuzz_support import fuzz_paths

if TYPE_CHECKING:
    from conftest import LiveServer

EXAMPLES = 40
OURS = (
    "/api/runs",
    "/api/runs/{run_id}",
    "/api/runs/{run_id}/samples.csv",
    "/api/runs/{run_id}/samples",
    "/api/runs/{run_id}/frequency-response",
    "/api/runs/{run_id}/replay",
    "/api/model",
    "/api/identify",
    "/api/annotations",
)


def test_fuzzing_the_runs_operations_finds_no_5xx(live_server: LiveServer) -> None:
    base = live_server.base_url
    for _ in range(2):
        httpx.post(base + "/api/start", timeout=10).raise_for_status()
        time.sleep(0.2)  # a few dozen ticks in each run
        httpx.post(base + "/api/stop", timeout=10).raise_for_status()
    res = fuzz_paths(
        base, OURS, EXAMPLES, timeout_s=30.0, negative_only=[("/api/identify", "post")]
    )
    st = httpx.get(base + "/api/status", timeout=10).json()
    print(
        f"\n{res.cases} fuzz cases over {len(OURS)} paths; "
        f"statuses {dict(sorted(res.statuses.items()))}"
    )
    assert res.failures == [], res.failures[:10]
    assert st["loop"]["tick_errors"] == 0
    assert res.cases >= 300
