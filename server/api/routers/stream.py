"""``/ws``: the live stream (hello, samples frames, events, gaps); auth/origin in the middleware."""

from __future__ import annotations

import asyncio
import contextlib
import json
import time

from fastapi import APIRouter, WebSocket

from server.jsonenc import dumps_text
from server.loop.hub import ClientQueue, Hub

router = APIRouter(tags=["stream"])

_HELP = 'this socket only streams; send {"type": "ping"} to check it'


@router.websocket("/ws")
async def ws_stream(websocket: WebSocket) -> None:
    """Stream to one client: its own queue and sender task; its messages are answered."""
    hub: Hub = websocket.app.state.hub
    await websocket.accept()
    q = hub.connect()
    sender = asyncio.create_task(hub.sender(websocket, q))
    receiver = asyncio.create_task(_receive(websocket, q))
    try:
        await asyncio.wait({sender, receiver}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        hub.disconnect(q)
        for task in (sender, receiver):
            task.cancel()
        for task in (sender, receiver):
            with contextlib.suppress(BaseException):
                await task


async def _receive(websocket: WebSocket, q: ClientQueue) -> None:
    """Answer the client's messages through its queue (never a second concurrent sender)."""
    while True:
        msg = await websocket.receive()
        if msg["type"] == "websocket.disconnect":
            return
        text = msg.get("text")
        if text is None:
            _reply(q, {"type": "error", "message": "binary messages are not understood; " + _HELP})
            continue
        try:
            data = json.loads(text)
        except ValueError:
            _reply(q, {"type": "error", "message": "not JSON; " + _HELP})
            continue
        kind = data.get("type") if isinstance(data, dict) else None
        if kind == "ping":
            _reply(q, {"type": "pong", "server_time": time.time(), "id": data.get("id")})
        else:
            shown = kind if isinstance(kind, str) and len(kind) <= 40 else "?"
            _reply(q, {"type": "error", "message": f"unknown message type {shown!r}; {_HELP}"})


def _reply(q: ClientQueue, obj: dict[str, object]) -> None:
    # A client flooding us while not reading: at most 32 replies wait; the rest are dropped.
    if q.n_other < 32:
        q.push_other(dumps_text(obj))
