"""The real rig as a plant: the rig protocol over UDP, one datagram each way per tick.

``UdpPlant`` is ``pam-control serve --plant udp --rig HOST:PORT``: the rules of the link
(sequence numbers, fault latch, watchdog, HOLD, link statistics) are
:class:`server.rig.link.RigLinkPlant`'s; this module adds the transport, a connected non-blocking
UDP socket with kernel receive timestamps where Linux gives them. It lives in ``server/`` because
it owns a socket and reads the wall clock (for round-trip times); the packet layouts are the pure
codec :mod:`pam_control.rigproto`.

The per-tick behaviour (``read``, ``write``, ``hold``, ``fault``, ``arm``, the sequence rule) is
described in :mod:`server.rig.link`.
"""

from __future__ import annotations

import socket
import struct
import sys
import time
from collections.abc import Iterable

from pam_control.plants.base import LinkStats
from server.rig.link import (
    DEFAULT_WATCHDOG_TICKS,
    JUMP_CONFIRM,
    JUMP_WINDOW,
    PHASE_TARGET_MS,
    RigLinkPlant,
    phase_step_ns,
)

__all__ = [
    "DEFAULT_WATCHDOG_TICKS",
    "JUMP_CONFIRM",
    "JUMP_WINDOW",
    "PHASE_TARGET_MS",
    "UdpPlant",
    "parse_rig_address",
    "phase_step_ns",
]

# A datagram larger than this is not ours; reading 256 bytes is enough to see that.
_RX_BUF = 256
# At most this many datagrams per read(), so a flood cannot stretch a tick.
_MAX_DRAIN = 256
# Linux's SO_TIMESTAMPNS (kernel receive timestamps, CLOCK_REALTIME); Python does not export it.
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@qq")


def parse_rig_address(rig: str) -> tuple[str, int]:
    """Split ``"HOST:PORT"`` (or ``"[v6addr]:PORT"``) into host and port.

    Raises
    ------
    ValueError
        Naming ``rig``, the expected form and the port's bounds.
    """
    form = f"rig must be HOST:PORT with PORT an integer in [1, 65535] (got {rig!r})"
    if not isinstance(rig, str) or ":" not in rig:
        raise ValueError(form)
    host, _, port_s = rig.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(form) from None
    if not host or not 1 <= port <= 65535:
        raise ValueError(form)
    return host, port


class UdpPlant(RigLinkPlant):
    """A rig speaking the rig protocol at ``HOST:PORT``.

    Parameters
    ----------
    rig : str
        ``"HOST:PORT"`` of the rig (or of ``pam-control rig``).
    watchdog_ticks : int
        Ticks without a fresh measurement tolerated before :attr:`fault` is raised (>= 1).
    Ts : float
        Sample time (s); the rig's own period should match it.

    Raises
    ------
    ValueError
        If ``rig`` is malformed or cannot be resolved, or ``watchdog_ticks`` < 1.
    """

    name = "udp"

    def __init__(self, rig: str, watchdog_ticks: int = DEFAULT_WATCHDOG_TICKS, Ts: float = 0.005):
        host, port = parse_rig_address(rig)
        super().__init__(rig, watchdog_ticks, Ts)
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        except (OSError, UnicodeError) as exc:
            raise ValueError(f"rig host {host!r} cannot be resolved: {exc}") from None
        family, _, _, _, sockaddr = infos[0]
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._kernel_ts = False
        if sys.platform.startswith("linux"):
            try:
                self._sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._kernel_ts = True
            except OSError:
                pass
        # connect(): the kernel then delivers only the rig's datagrams and picks our source port.
        try:
            self._sock.connect(sockaddr)
        except OSError as exc:
            self._sock.close()
            raise ValueError(f"rig {rig!r}: cannot open a UDP socket to it: {exc}") from None
        self._closed = False

    def _drain(self) -> Iterable[tuple[bytes, int]]:
        out: list[tuple[bytes, int]] = []
        sock = self._sock
        for _ in range(_MAX_DRAIN):
            try:
                if self._kernel_ts:
                    data, anc, _flags, _addr = sock.recvmsg(_RX_BUF, 64)
                    t_rx = _kernel_time_ns(anc)
                else:
                    data = sock.recv(_RX_BUF)
                    t_rx = 0
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                # ECONNREFUSED after an ICMP port-unreachable (no rig yet) and the like: the
                # error is consumed by raising it, so carry on draining.
                self.rx_errors += 1
                continue
            except Exception:  # closed socket, anything else: never into the loop
                self.rx_errors += 1
                break
            out.append((data, t_rx or time.time_ns()))
        return out

    def _transmit(self, pkt: bytes) -> bool:
        try:
            self._sock.send(pkt)
        except Exception:  # OSError (no rig yet, buffer full) or a closed socket
            return False
        return True

    def _rtt_clock(self) -> str:
        return "kernel" if self._kernel_ts else "user"

    def _transport_stats(self) -> LinkStats:
        return {"transport": "udp"}

    def close(self) -> None:
        """Close the socket (idempotent). Reads and writes after this are counted errors."""
        if not self._closed:
            self._closed = True
            self._sock.close()

    # -- internals -----------------------------------------------------------------------------


def _kernel_time_ns(anc: list[tuple[int, int, bytes]]) -> int:
    for level, kind, data in anc:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= 16:
            s, ns = _TIMESPEC.unpack_from(data)
            return s * 1_000_000_000 + ns
    return 0
