"""Fuzz the live server's OpenAPI schema (schemathesis): no request may get a 5xx.

Each of the server's own operations gets ``EXAMPLES`` generated requests that follow the schema
(positive) and as many that break it (negative: wrong types, out-of-range numbers, missing and
unknown fields), sent to a real uvicorn on 127.0.0.1. The run is bounded by the example counts
(about 25 s here, 700 cases). The operations of other routers (``/api/runs``, ``/api/model``,
``/api/identify``) are left to their own tests.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import httpx
from fuzz_support import fuzz_paths

if TYPE_CHECKING:
    from conftest import LiveServer

EXAMPLES = 60
OURS = (
    "/api/status",
    "/api/start",
    "/api/stop",
    "/api/reset",
    "/api/estop",
    "/api/controller",
    "/api/controller/presets",
    "/api/controller/kinds",
    "/api/safety",
    "/api/reference",
    "/api/load",
    "/api/samples",
    "/api/layouts",
    "/api/layouts/signals",
    "/api/layouts/{name}",
    "/metrics",
    "/healthz",
)


def test_fuzzing_the_openapi_schema_finds_no_5xx(live_server: LiveServer) -> None:
    base = live_server.base_url
    res = fuzz_paths(base, OURS, EXAMPLES, timeout_s=10.0)
    st = httpx.get(base + "/api/status", timeout=10).json()
    print(
        f"\n{res.cases} fuzz cases over {len(OURS)} paths; "
        f"statuses {dict(sorted(res.statuses.items()))}"
    )
    print(f"no negative cases possible for: {', '.join(res.no_negative)}")
    print(f"loop after fuzzing: state {st['state']}, tick errors {st['loop']['tick_errors']}")
    assert res.failures == [], res.failures[:10]
    assert st["loop"]["tick_errors"] == 0
    assert res.cases >= 400
