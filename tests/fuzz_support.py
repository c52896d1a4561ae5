"""Schema fuzzing shared by the fuzz tests of the server and of the runs API (schemathesis)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Any

import httpx
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode


@dataclass
class FuzzResult:
    """What a fuzz run sent and got back."""

    cases: int = 0
    statuses: Counter[int] = field(default_factory=Counter)
    failures: list[str] = field(default_factory=list)
    no_negative: list[str] = field(default_factory=list)


def fuzz_paths(
    base: str,
    paths: Collection[str],
    examples: int,
    timeout_s: float = 10.0,
    negative_only: Collection[tuple[str, str]] = (),
) -> FuzzResult:
    """Send ``examples`` positive and as many negative requests to each operation of ``paths``.

    The schema is the live server's own ``/openapi.json``, cut down to ``paths`` (which must all
    exist). ``negative_only`` lists ``(path, method)`` pairs whose valid requests are too costly
    to fuzz. Any 5xx is recorded as a failure with the request that caused it.
    """
    spec: dict[str, Any] = httpx.get(base + "/openapi.json", timeout=10).json()
    spec["paths"] = {p: v for p, v in spec["paths"].items() if p in paths}
    assert set(spec["paths"]) == set(paths)
    schema = schemathesis.openapi.from_dict(spec)
    res = FuzzResult()
    for path, methods in spec["paths"].items():
        for method in methods:
            op = schema[path][method.upper()]
            modes = [GenerationMode.POSITIVE, GenerationMode.NEGATIVE]
            if (path, method) in negative_only:
                modes = [GenerationMode.NEGATIVE]
            for mode in modes:

                @settings(
                    max_examples=examples,
                    deadline=None,
                    database=None,
                    derandomize=True,
                    phases=[Phase.explicit, Phase.generate],
                    suppress_health_check=list(HealthCheck),
                )
                @given(case=op.as_strategy(generation_mode=mode))
                def run(case: schemathesis.Case) -> None:
                    res.cases += 1
                    resp = case.call(base_url=base, timeout=timeout_s)
                    res.statuses[resp.status_code] += 1
                    if resp.status_code >= 500:
                        res.failures.append(
                            f"{case.method} {case.formatted_path} {case.query!r} {case.body!r}: "
                            f"{resp.status_code} {resp.text[:200]}"
                        )

                try:
                    run()
                except Unsatisfiable:
                    # nothing to break: an operation without parameters or body
                    assert mode is GenerationMode.NEGATIVE
                    res.no_negative.append(f"{method.upper()} {path}")
    return res
