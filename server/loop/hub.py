"""The WebSocket hub: samples frames, events, per-client bounded queues, history, listeners.

The hub runs on the event loop. Every ``1 / frame_hz`` s it drains the loop's outbox and, in tick
order: appends the samples to the history (for ``/api/samples``), passes samples and events to the
registered listeners (run storage), and serialises each run of consecutive samples once into a
``samples`` frame and each event into an ``event`` message, which it pushes to every client's
queue. Pushing never awaits: each client has its own sender task that drains its queue. When a
client's queue holds more than its bound of samples, the oldest frames are dropped and the client
is sent a ``gap`` message (``from_k``, ``to_k``, ``dropped``) before the next frame, so a slow or
stalled client never slows the loop or the other clients.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import time
from collections import deque
from typing import Any, Protocol

from pam_control.loop import TRACE_COLUMNS, Sample
from server.jsonenc import clean, dumps_text
from server.loop.wire import LoopUnavailableError
from server.port.events import AnyEvent
from server.port.port import LoopPort

__all__ = ["ClientQueue", "Hub", "samples_columns"]

log = logging.getLogger("pam_control.server")

_FLOAT_COLUMNS = tuple(c for c in TRACE_COLUMNS if c != "k")


def samples_columns(samples: list[Sample]) -> dict[str, list[Any]]:
    """Column-wise form of ``samples`` (trace column names), non-finite floats as None."""
    if not samples:
        return {c: [] for c in TRACE_COLUMNS}
    cols = list(zip(*samples, strict=True))
    out: dict[str, list[Any]] = {"k": list(cols[0])}
    for name, col in zip(_FLOAT_COLUMNS, cols[1:], strict=True):
        # x - x is 0.0 for a finite float and NaN for NaN or +/-inf.
        out[name] = [x if x - x == 0.0 else None for x in col]
    return out


class ClientQueue:
    """One client's bounded backlog of outgoing messages.

    Parameters
    ----------
    max_samples : int
        Samples that may wait; beyond, the oldest frames are dropped (a gap).
    max_other : int
        Event/control messages that may wait; beyond, the oldest of them are dropped.
    """

    def __init__(self, max_samples: int, max_other: int = 1000) -> None:
        self.max_samples = max(1, max_samples)
        self.max_other = max_other
        # (n_samples, k_first, k_last, text); n_samples = 0 for events and control messages.
        self.items: deque[tuple[int, int, int, str]] = deque()
        self.n_samples = 0
        self.n_other = 0
        self.gap: list[int] | None = None  # [from_k, to_k, dropped]
        self.gaps = 0
        self.dropped_samples = 0
        self.dropped_other = 0
        self.sent = 0
        self.wake = asyncio.Event()
        self.closed = False

    def push_frame(self, n: int, k0: int, k1: int, text: str) -> None:
        """Queue a samples frame of ``n`` ticks k0..k1, dropping the oldest frames if over."""
        self.items.append((n, k0, k1, text))
        self.n_samples += n
        if self.n_samples > self.max_samples:
            self._drop_oldest_frames()
        self.wake.set()

    def push_other(self, text: str) -> None:
        """Queue an event or control message."""
        self.items.append((0, 0, 0, text))
        self.n_other += 1
        if self.n_other > self.max_other:
            for i, it in enumerate(self.items):
                if it[0] == 0:
                    del self.items[i]
                    self.n_other -= 1
                    self.dropped_other += 1
                    break
        self.wake.set()

    def _drop_oldest_frames(self) -> None:
        kept: deque[tuple[int, int, int, str]] = deque()
        items = self.items
        while self.n_samples > self.max_samples and items:
            it = items.popleft()
            n, k0, k1, _ = it
            if n == 0:
                kept.append(it)  # events are small and rare: keep them
                continue
            self.n_samples -= n
            self.dropped_samples += n
            if self.gap is None:
                self.gap = [k0, k1, n]
                self.gaps += 1
            else:
                self.gap[1] = k1
                self.gap[2] += n
        kept.extend(items)
        self.items = kept

    def pop(self) -> str | None:
        """Next message to send (a pending ``gap`` first), or None when empty."""
        if self.gap is not None:
            from_k, to_k, dropped = self.gap
            self.gap = None
            return dumps_text({"type": "gap", "from_k": from_k, "to_k": to_k, "dropped": dropped})
        if not self.items:
            return None
        n, _k0, _k1, text = self.items.popleft()
        if n:
            self.n_samples -= n
        else:
            self.n_other -= 1
        return text


class SendsText(Protocol):
    """What the sender needs from a WebSocket."""

    async def send_text(self, data: str) -> None:
        """Send one text message."""


class Hub:
    """Fan-out of the loop's samples and events to WebSocket clients, history and listeners.

    Parameters
    ----------
    service : LoopPort
        The loop whose outbox is drained.
    frame_hz : float
        Samples frames per second (20-50).
    queue_s : float
        Per-client backlog bound in seconds of ticks.
    history_s : float
        Sample history kept for ``/api/samples`` (s).
    """

    def __init__(
        self,
        service: LoopPort,
        frame_hz: float = 40.0,
        queue_s: float = 2.0,
        history_s: float = 60.0,
    ) -> None:
        self.service = service
        self.frame_period_s = 1.0 / frame_hz
        self.queue_samples = max(1, round(queue_s / service.Ts))
        self.history: deque[Sample] = deque(maxlen=max(1, round(history_s / service.Ts)))
        self.events: deque[AnyEvent] = deque(maxlen=1000)
        self.clients: set[ClientQueue] = set()
        self.frames = 0
        self.listener_errors = 0
        self.connects = 0

    # -- clients -----------------------------------------------------------------------------
    def connect(self, hello_status: dict[str, Any] | None = None) -> ClientQueue:
        """Register a client; its queue starts with the ``hello`` message."""
        q = ClientQueue(self.queue_samples)
        try:
            status = hello_status if hello_status is not None else self.status()
        except LoopUnavailableError as exc:  # the loop process is down: say so, and why
            status = exc.body
        # columns: the samples frames' trace columns in order (TRACE_COLUMNS), so the page
        # keeps no copy of the list.
        hello = {"type": "hello", "server_time": time.time(), "status": status}
        hello["columns"] = list(TRACE_COLUMNS)
        q.push_other(dumps_text(hello))
        self.clients.add(q)
        self.connects += 1
        return q

    def disconnect(self, q: ClientQueue) -> None:
        """Unregister a client."""
        q.closed = True
        self.clients.discard(q)

    async def sender(self, ws: SendsText, q: ClientQueue) -> None:
        """Drain ``q`` into ``ws`` until cancelled or the socket fails."""
        while not q.closed:
            await q.wake.wait()
            q.wake.clear()
            while True:
                msg = q.pop()
                if msg is None:
                    break
                await ws.send_text(msg)
                q.sent += 1

    def status(self) -> dict[str, Any]:
        """``/api/status``: the loop's status plus the hub's figures."""
        st = self.service.status_body()
        st["clients"] = len(self.clients)
        st["stream"] = {
            "frame_hz": 1.0 / self.frame_period_s,
            "queue_samples": self.queue_samples,
            "gaps": sum(c.gaps for c in self.clients),
            "history_ticks": len(self.history),
        }
        return st

    # -- the pump ------------------------------------------------------------------------------
    async def run(self) -> None:
        """Pump every frame period until cancelled (a task owned by the lifespan)."""
        period = self.frame_period_s
        while True:
            await asyncio.sleep(period)
            try:
                self.pump()
            except Exception:  # pragma: no cover - a bug here must not stop the stream
                log.exception("hub pump failed")

    def pump(self) -> None:
        """Drain the outbox once and fan it out, in order."""
        items = self.service.drain()
        if not items:
            return
        batch: list[Sample] = []
        for it in items:
            if isinstance(it, dict):
                if batch:
                    self._samples(batch)
                    batch = []
                self._event(it)
            else:
                batch.append(it)
        if batch:
            self._samples(batch)

    def _samples(self, batch: list[Sample]) -> None:
        self.history.extend(batch)
        for lst in self.service.listeners:
            try:
                lst.on_samples(batch)
            except Exception:
                self.listener_errors += 1
                if self.listener_errors <= 10:
                    log.exception("listener %r failed on samples", lst)
        if not self.clients:
            return
        frame: dict[str, Any] = {"type": "samples", "k0": batch[0].k, "n": len(batch)}
        frame.update(samples_columns(batch))
        frame["sent_at"] = time.time()
        text = dumps_text(frame)
        self.frames += 1
        n, k0, k1 = len(batch), batch[0].k, batch[-1].k
        for c in self.clients:
            c.push_frame(n, k0, k1, text)

    def _event(self, event: AnyEvent) -> None:
        ev: AnyEvent = clean(event)  # the same keys, non-finite floats as None
        self.events.append(ev)
        for lst in self.service.listeners:
            try:
                lst.on_event(ev)
            except Exception:
                self.listener_errors += 1
                if self.listener_errors <= 10:
                    log.exception("listener %r failed on an event", lst)
        if self.clients:
            text = dumps_text({"type": "event", **ev})
            for c in self.clients:
                c.push_other(text)

    # -- history -------------------------------------------------------------------------------
    def last_samples(self, n: int) -> list[Sample]:
        """The last ``n`` samples of the history (fewer if it holds fewer)."""
        h = self.history
        start = max(0, len(h) - n)
        return list(itertools.islice(h, start, None))

    def events_since(self, k0: int) -> list[AnyEvent]:
        """Events of the history with ``k >= k0``."""
        return [e for e in self.events if e.get("k", -1) >= k0]
