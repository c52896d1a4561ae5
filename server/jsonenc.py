"""The server's one JSON encoder: strict JSON with orjson, NaN and infinities as ``null``.

Every JSON the server writes -- REST replies, WebSocket messages, the run database's JSON
columns, the events crossing to and from the loop process -- goes through :func:`dumps`, so one
place decides what a value looks like:

* a non-finite float (NaN, +/-inf) is ``null`` (JSON has none; the dashboard shows a gap);
* a numpy scalar is its Python value (``.item()``), a numpy array its ``.tolist()``; not
  orjson's ``OPT_SERIALIZE_NUMPY``, which writes a float32 in its shortest float32 form (0.1)
  where ``.item()`` gives the double the value is (0.10000000149011612);
* an object with ``to_dict()`` (a fit, a model, a config; dataclasses included) is its dict,
  any other unknown object ``str(obj)``; a dict key that is not a string is ``str``-like
  (orjson's ``OPT_NON_STR_KEYS``); a datetime is ``str(dt)``;
* an integer beyond 64 bits or nesting deeper than orjson's 254 levels falls back to the
  standard library on the :func:`clean` copy, so nothing a client echoes can make it fail.

:func:`clean` gives the same values as plain Python objects for a reply that FastAPI serialises
itself; :class:`JsonResponse` is a response rendered by :func:`dumps`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import numpy as np
import orjson
from fastapi.responses import JSONResponse

__all__ = ["JsonResponse", "clean", "dumps", "dumps_text"]

_OPTIONS = (
    orjson.OPT_NON_STR_KEYS | orjson.OPT_PASSTHROUGH_DATACLASS | orjson.OPT_PASSTHROUGH_DATETIME
)


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    to_dict = getattr(obj, "to_dict", None)
    if callable(to_dict):
        return to_dict()
    if isinstance(obj, Mapping):
        return dict(obj)
    return str(obj)


def _fallback(obj: Any) -> Any:
    """``obj`` as plain JSON-able Python values, for the standard library's encoder."""
    if isinstance(obj, float):
        return obj if obj - obj == 0.0 else None  # x - x is NaN for NaN and +/-inf
    if isinstance(obj, str | int | bool) or obj is None:
        return obj
    if isinstance(obj, Mapping):
        return {k if isinstance(k, str) else str(k): _fallback(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_fallback(v) for v in obj]
    return _fallback(_default(obj))


def _stdlib(obj: Any) -> bytes:
    return json.dumps(_fallback(obj), separators=(",", ":"), ensure_ascii=False).encode()


def dumps(obj: Any) -> bytes:
    """Encode ``obj`` as compact UTF-8 JSON, non-finite floats as ``null``.

    Parameters
    ----------
    obj : object
        Dicts, lists, tuples, str, int, float, bool, None, numpy scalars and arrays, objects
        with ``to_dict()``; anything else is written as ``str(obj)``.

    Returns
    -------
    bytes
        The JSON text.

    Examples
    --------
    >>> dumps({"theta_deg": float("nan"), "k": np.int64(3)})
    b'{"theta_deg":null,"k":3}'
    """
    try:
        return orjson.dumps(obj, default=_default, option=_OPTIONS)
    except orjson.JSONEncodeError:  # an int beyond 64 bits, or nested beyond 254 levels
        return _stdlib(obj)


def dumps_text(obj: Any) -> str:
    """:func:`dumps` as a ``str`` (a WebSocket text message, a database JSON column)."""
    return dumps(obj).decode()


def clean(obj: Any) -> Any:
    """``obj`` as the plain Python values :func:`dumps` writes (NaN/inf as None).

    For a reply FastAPI encodes itself (a route returning a dict), and for values kept and
    handed on (events to the listeners): the decoded :func:`dumps`, so the two never differ.
    """
    try:
        return orjson.loads(orjson.dumps(obj, default=_default, option=_OPTIONS))
    except orjson.JSONEncodeError:
        return json.loads(_stdlib(obj))


class JsonResponse(JSONResponse):
    """A JSON reply rendered by :func:`dumps` (NaN/inf as ``null``, never a 500)."""

    def render(self, content: Any) -> bytes:
        """The body: ``dumps(content)``."""
        return dumps(content)
