"""The rig emulator on a serial line: ``pam-control rig --serial`` (a pty, or a given device).

:class:`SerialRigEmulator` is :class:`server.rig.emulator.RigEmulator` (the same simulated plant,
clock, command timeout and status bits) with the serial transport of docs/rig-protocol.md: each
packet in a COBS + CRC-16 frame (:mod:`pam_control.serialframe`). By default it makes a
pseudo-terminal pair with :func:`os.openpty` and serves its master side; the slave's path
(``/dev/pts/N``) is what ``serve --plant serial --rig`` opens, so the whole serial path runs without
hardware. Like a board on USB it sends a measurement every tick from the start, commands or not.

Its UDP socket stays, bound to loopback, for the emulator-only control datagrams of
:func:`server.rig.emulator.control_request` (pause, resume, status, ...; protocol packets on it are
ignored), plus one op of its own, ``line``: inject faults of the serial line into the next
measurements -- ``garbage`` (random bytes and a delimiter before the frame), ``cut`` (the frame
cut short: that measurement is lost), ``crc`` (one byte of the frame flipped: lost too) -- and
``reboot``, a microcontroller reset: its sequence restarts at 1, no command is in force, and, as
docs/rig-protocol.md asks of a rig after a reset, its first :data:`BOOT_PACKETS` measurements
carry HOLDING | CMD_TIMEOUT and no command is accepted before they have gone, so a server running
on it trips and says why.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import time
import tty
from typing import Any

from pam_control.plants.base import Plant
from pam_control.rigproto import (
    MEASUREMENT_MAGIC,
    MEASUREMENT_SIZE,
    STATUS_CMD_TIMEOUT,
    STATUS_HOLDING,
    VERSION,
)
from pam_control.serialframe import Deframer, encode_frame
from server.rig.emulator import CONTROL_MAGIC, RigEmulator

__all__ = ["BOOT_PACKETS", "LINE_FAULTS", "SERIAL_PEER", "SerialRigEmulator"]

#: Measurements after a reset that carry HOLDING | CMD_TIMEOUT before commands are accepted.
BOOT_PACKETS = 3

#: The peer address the serial line stands for in the emulator's bookkeeping.
SERIAL_PEER = ("serial", 0)
#: Faults ``line`` can inject.
LINE_FAULTS = ("garbage", "cut", "crc")


class SerialRigEmulator(RigEmulator):
    """A simulated rig behind the serial transport.

    Parameters
    ----------
    plant : Plant
        The simulated rig, as for :class:`server.rig.emulator.RigEmulator`.
    device : str or None
        A serial device to serve (opened with pyserial at ``baud``); None: a new pty pair.
    baud : int
        Line rate when ``device`` is given (a pty has none).
    control_port : int
        UDP port on 127.0.0.1 for control datagrams (0: any free port; see :attr:`address`).
    **kwargs
        ``drop``, ``delay_ms``, ``garbage``, ``timeout_ms``, ``seed``, ``catch_up``, ``log``: as
        for the UDP emulator (``garbage`` here injects line garbage).
    """

    def __init__(
        self,
        plant: Plant,
        device: str | None = None,
        *,
        baud: int = 1_000_000,
        control_port: int = 0,
        **kwargs: Any,
    ) -> None:
        super().__init__(plant, "127.0.0.1", control_port, **kwargs)
        self._port: Any = None
        self._slave_fd: int | None = None
        if device is None:
            master, slave = os.openpty()
            tty.setraw(slave)  # no echo, no line editing, no CR/LF mapping: a byte pipe
            tty.setraw(master)
            self._fd = master
            self._slave_fd = slave  # kept open: the pty stays up while the server reopens it
            self.device = os.ttyname(slave)
        else:
            import serial  # pyserial

            self._port = serial.Serial(device, baudrate=baud, timeout=0, write_timeout=0)
            self._fd = self._port.fileno()
            self.device = device
        os.set_blocking(self._fd, False)
        self._deframer = Deframer()
        self._line_faults: list[str] = []
        self._peer = SERIAL_PEER  # a board sends from power-up, commands or not
        self._resync = True
        self._boot_left = 0  # measurements still to send after a reboot before accepting commands
        for key in ("cmd_ignored_boot", "line_garbage", "line_cut", "line_crc", "frame_errors"):
            self.stats[key] = 0
        for key in ("reboots", "tx_full"):
            self.stats[key] = 0

    # -- faults of the line --------------------------------------------------------------------

    def inject_line(self, kind: str, count: int = 1) -> None:
        """Put ``count`` faults of ``kind`` (one of :data:`LINE_FAULTS`) on the next measurements.

        Raises
        ------
        ValueError
            For an unknown kind or a count outside [1, 1000].
        """
        if kind not in LINE_FAULTS:
            raise ValueError(f"kind must be one of {', '.join(LINE_FAULTS)} (got {kind!r})")
        if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 1000:
            raise ValueError(f"count must be an integer in [1, 1000] (got {count!r})")
        with self._lock:
            self._line_faults.extend([kind] * count)

    def reboot(self) -> None:
        """A microcontroller reset: sequence from 1 again, no command, holding until one comes."""
        with self._lock:
            self._meas_seq = 0
            self._cmd = None
            self._t0_ns = None
            self._boot_left = BOOT_PACKETS
            self._inject_bits = STATUS_HOLDING | STATUS_CMD_TIMEOUT  # held for BOOT_PACKETS
            self._inject_left = BOOT_PACKETS
            self._deframer.reset()
            self.stats["reboots"] += 1
            self._resync = True
            self._log("reboot: sequence restarts, holding until a command comes")

    def _control(self, body: bytes, addr: Any) -> bytes | None:
        try:
            req = json.loads(body.decode("utf-8"))
        except (ValueError, UnicodeDecodeError):
            req = None
        # The control socket is bound to 127.0.0.1: only this machine reaches it.
        if isinstance(req, dict) and req.get("op") in ("line", "reboot"):
            try:
                if req["op"] == "line":
                    self.inject_line(req.get("kind"), req.get("count", 1))  # type: ignore[arg-type]
                else:
                    self.reboot()
                reply: dict[str, Any] = {"ok": True, "status": self.status()}
            except ValueError as exc:
                reply = {"ok": False, "error": str(exc)}
            return CONTROL_MAGIC + json.dumps(reply, default=str).encode()
        return super()._control(body, addr)

    def handle_datagram(self, data: bytes, addr: Any, now_ns: int) -> bytes | None:
        """As the UDP emulator's; commands are ignored while booting after a :meth:`reboot`."""
        if addr == SERIAL_PEER:
            with self._lock:
                if self._boot_left > 0:
                    self.stats["cmd_ignored_boot"] += 1
                    return None
        return super().handle_datagram(data, addr, now_ns)

    def _garbage_packet(self, good: bytes) -> bytes:
        # ``garbage`` > 0: random bytes on the line, ended by a delimiter (written raw).
        return self._rng_out.randbytes(self._rng_out.randrange(1, 3 * MEASUREMENT_SIZE)) + b"\x00"

    # -- the line ------------------------------------------------------------------------------

    def _sendto(self, pkt: bytes, addr: Any) -> None:
        good = len(pkt) == MEASUREMENT_SIZE and pkt[:4] == MEASUREMENT_MAGIC and pkt[4] == VERSION
        if not good:
            self._write(pkt)  # injected garbage: raw bytes, counted when it was made
            return
        frame = encode_frame(pkt)
        with self._lock:
            fault = self._line_faults.pop(0) if self._line_faults else None
            resync = self._resync
        if fault == "garbage":
            junk = self._rng_out.randbytes(self._rng_out.randrange(1, 3 * MEASUREMENT_SIZE))
            frame = junk + b"\x00" + frame
        elif fault == "cut":
            frame = frame[: len(frame) // 2] + b"\x00"
        elif fault == "crc":
            bad = bytearray(frame)
            i = len(bad) // 2
            bad[i] = (bad[i] ^ 0x5A) or 0x5A  # never a 0x00: one frame, a wrong CRC
            frame = bytes(bad)
        if resync:
            frame = b"\x00" + frame
        ok = self._write(frame)
        with self._lock:
            if fault is not None:
                self.stats["line_" + fault] += 1
            self._resync = not ok
            if self._boot_left > 0:
                self._boot_left -= 1
            if fault is None or fault == "garbage":
                self.stats["meas_sent" if ok else "send_errors"] += 1

    def _write(self, data: bytes) -> bool:
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            self.stats["tx_full"] += 1  # nobody reads the line: the pty buffer is full
            return False
        except OSError:
            return False
        return n == len(data)

    def _io_loop(self) -> None:
        sock = self._sock
        fd = self._fd
        sfd, wfd = sock.fileno(), self._wake_r.fileno()
        nxt: int | None = None
        while not self._stop.is_set():
            timeout = 0.1
            if nxt is not None:
                timeout = max(0.0, min(timeout, (nxt - time.monotonic_ns()) * 1e-9))
            try:
                ready, _, _ = select.select(
                    [sock.fileno(), self._wake_r.fileno(), fd], [], [], timeout
                )
            except (OSError, ValueError):
                return  # closed under us: stopping
            if wfd in ready:
                with contextlib.suppress(OSError):
                    while self._wake_r.recv(512):
                        pass
            if fd in ready:
                try:
                    data = os.read(fd, 4096)
                except (BlockingIOError, InterruptedError):
                    data = b""
                except OSError:
                    # EIO on a pty master while no one has the slave open: wait a little.
                    data = b""
                    time.sleep(0.01)
                if data:
                    now = time.monotonic_ns()
                    before = self._deframer.errors
                    pkts = self._deframer.feed(data)
                    with self._lock:
                        self.stats["frame_errors"] += self._deframer.errors - before
                    for pkt in pkts:
                        if pkt[:4] != CONTROL_MAGIC:  # no emulator control over the line
                            self.handle_datagram(pkt, SERIAL_PEER, now)
            if sfd in ready:
                for _ in range(256):
                    try:
                        dgram, addr = sock.recvfrom(2048)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        continue
                    if dgram[:4] != CONTROL_MAGIC:
                        continue  # protocol packets come over the line only
                    reply = self.handle_datagram(dgram, addr, time.monotonic_ns())
                    if reply is not None:
                        with contextlib.suppress(OSError):
                            sock.sendto(reply, addr)
            nxt = self.release_due(time.monotonic_ns())

    def stop(self) -> None:
        """Stop the threads, close the line and the control socket (idempotent)."""
        super().stop()
        if self._port is not None:
            with contextlib.suppress(Exception):
                self._port.close()
            self._port = None
        else:
            for fd in (self._fd, self._slave_fd):
                if fd is not None and fd >= 0:
                    with contextlib.suppress(OSError):
                        os.close(fd)
            self._fd = -1
            self._slave_fd = None
