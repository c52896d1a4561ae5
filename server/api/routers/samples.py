"""``GET /api/samples?last=N``: the last N ticks, column-wise, with the events among them.

A full history is 12 000 ticks of 13 columns (60 s at 200 Hz), a few MB of JSON: built on the
event loop it would hold every WebSocket frame and request behind it for tens of ms. Only the
snapshot is taken on the loop (a list of the immutable samples, and the events); the columns
and the JSON (:func:`server.jsonenc.dumps`) are made in a worker thread, and the bytes go out in
64 KB pieces. The JSON is the one ``json.dumps`` would write, value for value (NaN and infinities
as null).
"""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse, StreamingResponse

from server.api.deps import HubDep
from server.api.schemas import SAMPLES_LAST_MAX
from server.jsonenc import dumps
from server.loop.hub import Sample, samples_columns
from server.port.events import AnyEvent

router = APIRouter(prefix="/api", tags=["samples"])

#: Bytes per piece of a streamed reply.
CHUNK_BYTES = 65536


def encode_samples(samples: list[Sample], events: list[AnyEvent]) -> bytes:
    """The reply's JSON: ``{"n", <trace columns>..., "events"}`` (non-finite floats as null).

    Parameters
    ----------
    samples : list of Sample
        The ticks, oldest first.
    events : list of dict
        The events among them.

    Returns
    -------
    bytes
        UTF-8 JSON.
    """
    # Column by column: one orjson call holds the interpreter lock for its whole run (a 2 MB
    # body at once: several ms), so the pieces let the web process's other threads (the e-stop
    # port's among them) in between. The bytes are those of one dumps() of the dict.
    parts = [b'{"n":', dumps(len(samples))]
    for name, col in samples_columns(samples).items():
        parts += [b",", dumps(name), b":", dumps(col)]
    parts += [b',"events":', dumps(events), b"}"]
    return b"".join(parts)


def _pieces(data: bytes) -> Iterator[bytes]:
    view = memoryview(data)
    for i in range(0, len(view), CHUNK_BYTES):
        yield bytes(view[i : i + CHUNK_BYTES])


@router.get("/samples", response_class=JSONResponse)
async def get_samples(
    hub: HubDep,
    last: Annotated[
        int,
        Query(ge=1, le=SAMPLES_LAST_MAX, description="how many of the newest ticks (>= 1)"),
    ] = 1000,
) -> StreamingResponse:
    """``{"n", "k": [...], "t": [...], ..., "events": [...]}``: trace columns, null for NaN.

    Holds at most the server's history (``history_s``, 60 s by default); ``n`` says how many.
    """
    samples = hub.last_samples(last)
    events = hub.events_since(samples[0].k) if samples else []
    data = await asyncio.to_thread(encode_samples, samples, events)
    return StreamingResponse(
        _pieces(data),
        media_type="application/json",
        headers={"content-length": str(len(data))},
    )
