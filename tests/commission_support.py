"""The commissioning sequence's outputs on fixed plants, as plain data (for the golden file).

``uv run python tests/commission_support.py FILE`` writes them; the file in
``tests/unit/data/commission_golden.json`` was written by the sequence as it was before it became
a step-wise generator (commit 87fa48e), and ``tests/unit/test_commission_steps.py`` checks the
sequence still gives exactly those numbers (floats compared as their bits).
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Callable
from typing import Any

import numpy as np

from pam_control.commissioning.sequence import CommissionSettings, run_commissioning
from pam_control.plants.base import Plant
from pam_control.plants.registry import make_plant
from pam_control.plants.rigfaults import InvertTheta, StuckSensor

FAST = CommissionSettings(ident_s=20.0, verify_s=10.0, small_s=6.0)


def _abort_at(k0: int) -> Callable[[int], bool]:
    return lambda k: k >= k0


#: name -> (plant factory, settings, run_commissioning keyword arguments)
CASES: dict[str, tuple[Callable[[], Plant], CommissionSettings, dict[str, Any]]] = {
    "twin_default": (lambda: make_plant("twin", seed=0), CommissionSettings(), {}),
    "twin_fast_load": (lambda: make_plant("twin", seed=0, load_kg=1.0), FAST, {}),
    "twin_itv": (
        lambda: make_plant("twin-itv", seed=2),
        CommissionSettings(seed=2),
        {"compare_preset": False},
    ),
    "inverted": (lambda: InvertTheta(make_plant("twin", seed=0, load_kg=1.0)), FAST, {}),
    "stuck": (lambda: StuckSensor(make_plant("twin", seed=0)), FAST, {}),
    "abort_1500": (lambda: make_plant("twin", seed=0), FAST, {"abort": _abort_at(1500)}),
}


def digest(a: np.ndarray) -> str:
    """sha256 of an array's float64 bytes."""
    return hashlib.sha256(np.ascontiguousarray(a, dtype=np.float64).tobytes()).hexdigest()


def _plain(v: Any) -> Any:
    if isinstance(v, float):
        return {"f": v.hex()}
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return _plain(v.item())
    return v


def outputs(name: str) -> dict[str, Any]:
    """The result of case ``name`` without its traces, and each trace's digests and length."""
    make, settings, kw = CASES[name]
    r = run_commissioning(make(), settings, **kw)
    traces = r.pop("traces")
    out = {"result": _plain(r), "traces": {}}
    for stage, tr in traces.items():
        out["traces"][stage] = {
            "n": len(tr),
            **{f: digest(getattr(tr, f)) for f in ("k", "t", "ref", "theta", "u", "u_raw", "e")},
        }
    return out


if __name__ == "__main__":
    data = {name: outputs(name) for name in CASES}
    with open(sys.argv[1], "w") as fh:
        json.dump(data, fh, indent=0, sort_keys=True)
