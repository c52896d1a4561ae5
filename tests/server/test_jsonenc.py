"""server.jsonenc, the one JSON encoder, against the cleaners it replaced (value for value)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson
import pytest

from server.jsonenc import JsonResponse, clean, dumps, dumps_text

NAN, INF = float("nan"), float("inf")


# -- the cleaners as they were (server/runs/storage.py, server/loop/hub.py, server/loop/shm.py)
# ---------------
def old_storage_clean(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, Mapping):
        return {str(k): old_storage_clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [old_storage_clean(v) for v in o]
    if hasattr(o, "item") and callable(o.item):  # numpy scalars
        return old_storage_clean(o.item())
    if hasattr(o, "to_dict") and callable(o.to_dict):
        return old_storage_clean(o.to_dict())
    return o


def old_storage_dumps(o: Any) -> str:
    return json.dumps(old_storage_clean(o), separators=(",", ":"), default=str)


def old_hub_jsonable(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: old_hub_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [old_hub_jsonable(v) for v in obj]
    return obj


def old_hub_dumps(obj: Any) -> str:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def old_shm_dumps(event: Any) -> bytes:
    return orjson.dumps(event, default=str, option=orjson.OPT_SERIALIZE_NUMPY)


@dataclass
class Fit:
    """A dataclass with ``to_dict`` (like pam_control.identify.ArxFit)."""

    a: list[float]
    K: float | None

    def to_dict(self) -> dict[str, Any]:
        return {"a": list(self.a), "K": self.K, "extra": (1, NAN)}


NESTED: dict[Any, Any] = {
    "theta_deg": NAN,
    "u": [1.5, INF, -INF, {"deep": [NAN, 0.1, -0.0, 1e-5, 1e300]}],
    "k": 12,
    "ok": True,
    "none": None,
    "text": "± 0.3 V",
    "tuple": (1, 2.5, NAN),
    7: "int key",
    "np": {
        "f64": np.float64(0.25),
        "f32": np.float32(0.1),
        "nan32": np.float32("nan"),
        "i64": np.int64(-3),
        "b": np.bool_(True),
    },
    "fit": Fit([-1.9, 0.95], INF),
}


def test_dumps_equals_the_storage_cleaner_value_for_value() -> None:
    assert json.loads(dumps(NESTED)) == json.loads(old_storage_dumps(NESTED))
    assert clean(NESTED) == old_storage_clean(NESTED)
    assert json.loads(dumps_text(NESTED)) == json.loads(old_storage_dumps(NESTED))


def test_dumps_equals_the_hub_encoder_on_plain_data() -> None:
    plain = {"type": "event", "x": [NAN, 1.0, (INF, 2)], "s": {"a": -INF, "b": "é"}}
    assert json.loads(dumps(plain)) == json.loads(old_hub_dumps(old_hub_jsonable(plain)))
    assert clean(plain) == old_hub_jsonable(plain)


@pytest.mark.parametrize("dtype", [np.float64, np.int64, np.int32])
def test_arrays_equal_the_shm_encoder(dtype: type) -> None:
    # The storage cleaner could not take an array of more than one element (.item() raises);
    # the loop process's event encoder (orjson's numpy mode) could, exactly for these dtypes.
    arr = np.array([[1, 2, 3], [4, 5, 6]], dtype=dtype)
    ev = {"kind": "x", "arr": arr, "one": arr[0, 0]}
    assert json.loads(dumps(ev)) == json.loads(old_shm_dumps(ev))
    with_nan = {"arr": np.array([1.0, NAN, INF, -INF])}
    assert (
        json.loads(dumps(with_nan))
        == json.loads(old_shm_dumps(with_nan))
        == {"arr": [1.0, None, None, None]}
    )


def test_float32_is_written_as_the_double_it_is() -> None:
    # orjson's numpy mode would write 0.1; the old cleaner (via .item()) the exact double.
    assert dumps(np.float32(0.1)) == b"0.10000000149011612"
    assert json.loads(dumps([np.array([0.1], dtype=np.float32)])) == [[float(np.float32(0.1))]]


def test_unknown_objects_big_ints_and_deep_nesting_do_not_fail() -> None:
    class Thing:
        def __str__(self) -> str:
            return "thing"

    assert json.loads(dumps({"t": Thing(), "s": {1, 2} - {1, 2}})) == {"t": "thing", "s": "set()"}
    big = {"id": 2**70, "x": NAN}
    assert json.loads(dumps(big)) == {"id": 2**70, "x": None} == clean(big)
    deep: Any = NAN
    for _ in range(300):
        deep = [deep]
    out = json.loads(dumps(deep))
    for _ in range(300):
        out = out[0]
    assert out is None


def test_json_response_renders_nan_as_null() -> None:
    r = JsonResponse({"v": NAN, "w": [INF, 1.0]}, status_code=422)
    assert r.status_code == 422 and json.loads(r.body) == {"v": None, "w": [None, 1.0]}
