"""The live stream on the Foxglove WebSocket protocol, for a user's Foxglove app beside ours.

Off by default; ``--foxglove-port PORT`` (``PAM_FOXGLOVE_PORT``; 0: a free port) starts the
foxglove-sdk's WebSocket server (the ``foxglove`` extra: ``pip install pam-control[foxglove]``) on
the server's loopback host. The SDK's server runs in its own native threads, outside this event
loop. A :class:`FoxgloveBridge` is a listener of the hub, like the run recorder: every frame it
logs each tick's sample on ``/pam/samples`` and each event on ``/pam/events``, JSON with a JSON
schema, and only while a Foxglove client is subscribed (``Channel.has_sinks``), so it costs
nothing otherwise. A message's log time is the tick's time on the wall clock:
``t0 + (k - k0) Ts`` from the first sample the bridge saw, so the ticks are exactly ``Ts`` apart
in Foxglove's plots, and an event sits at its tick.

The Foxglove protocol has no authentication, so the port is refused on anything but a loopback
host (the main port's token cannot guard it); a user who needs it elsewhere tunnels it (ssh -L).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any

from pam_control.loop import TRACE_COLUMNS, Sample
from server.port.events import AnyEvent

__all__ = ["EVENTS_TOPIC", "SAMPLES_TOPIC", "FoxgloveBridge", "FoxgloveUnavailableError"]

log = logging.getLogger(__name__)

SAMPLES_TOPIC = "/pam/samples"
EVENTS_TOPIC = "/pam/events"

#: Units of the trace columns, in the samples' schema (``description``).
_UNITS = {
    "k": "tick",
    "t": "s (run time)",
    "u": "V",
    "u_raw": "V",
    "u1": "V",
    "u2": "V",
    "p_hat": "deg",
    "p_true": "deg",
}


class FoxgloveUnavailableError(RuntimeError):
    """The foxglove-sdk package is not installed (the ``foxglove`` extra)."""


def samples_schema() -> dict[str, Any]:
    """The JSON schema of one ``/pam/samples`` message: every trace column, by name."""
    props: dict[str, Any] = {}
    for c in TRACE_COLUMNS:
        unit = _UNITS.get(c, "deg")
        props[c] = {"type": "integer" if c == "k" else ["number", "null"], "description": unit}
    return {"title": "pam_control.Sample", "type": "object", "properties": props}


def events_schema() -> dict[str, Any]:
    """The JSON schema of one ``/pam/events`` message (an event as on ``/ws``)."""
    return {
        "title": "pam_control.Event",
        "type": "object",
        "properties": {"kind": {"type": "string"}, "k": {"type": ["integer", "null"]}},
        "additionalProperties": True,
    }


class FoxgloveBridge:
    """The hub's samples and events, logged to a foxglove-sdk WebSocket server.

    Parameters
    ----------
    host : str
        Loopback bind address.
    port : int
        TCP port (0: a free one; :attr:`port` is the one bound).
    Ts : float
        The loop's sample time (s): log times are ``t0 + (k - k0) Ts``.

    Raises
    ------
    FoxgloveUnavailableError
        Without the foxglove-sdk package.
    OSError
        The port cannot be bound.
    """

    def __init__(self, host: str, port: int, Ts: float) -> None:
        try:
            import foxglove
        except ImportError:
            raise FoxgloveUnavailableError(
                "--foxglove-port needs the foxglove-sdk package: "
                "pip install 'pam-control[foxglove]'"
            ) from None
        self.Ts = float(Ts)
        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(
                name="pam-control", host=host, port=int(port), context=self._ctx
            )
        except Exception as exc:  # the SDK raises its own error type for a bind failure
            raise OSError(f"foxglove port {host}:{port}: {exc}") from exc
        self.port = int(self._server.port)
        self._samples = foxglove.Channel(
            SAMPLES_TOPIC, schema=samples_schema(), message_encoding="json", context=self._ctx
        )
        self._events = foxglove.Channel(
            EVENTS_TOPIC, schema=events_schema(), message_encoding="json", context=self._ctx
        )
        self._k0: int | None = None
        self._t0_ns = 0
        self.samples_logged = 0
        self.events_logged = 0

    def _log_time(self, k: int) -> int:
        if self._k0 is None:
            self._k0 = k
            self._t0_ns = time.time_ns()
        return self._t0_ns + round((k - self._k0) * self.Ts * 1e9)

    def on_samples(self, samples: Sequence[Sample]) -> None:
        """Log each tick (the hub's pump calls this every frame); nothing without a client."""
        if not samples:
            return
        if not self._samples.has_sinks():
            self._log_time(samples[-1].k)  # keep the clock anchored for a later subscriber
            return
        ch = self._samples
        for s in samples:
            msg = {c: (v if v == v else None) for c, v in zip(TRACE_COLUMNS, s, strict=True)}
            ch.log(msg, log_time=self._log_time(s.k))
        self.samples_logged += len(samples)

    def on_event(self, event: AnyEvent) -> None:
        """Log an event at its tick's log time."""
        if not self._events.has_sinks():
            return
        k = event.get("k")
        when = self._log_time(k) if isinstance(k, int) else time.time_ns()
        self._events.log(dict(event), log_time=when)
        self.events_logged += 1

    def status(self) -> dict[str, Any]:
        """For ``GET /api/loop``: the port and what was logged."""
        return {
            "port": self.port,
            "topics": [SAMPLES_TOPIC, EVENTS_TOPIC],
            "samples_logged": self.samples_logged,
            "events_logged": self.events_logged,
        }

    def close(self) -> None:
        """Stop the Foxglove server."""
        try:
            self._server.stop()
        except Exception as exc:  # pragma: no cover - best effort at shutdown
            log.warning("foxglove server stop: %s", exc)
