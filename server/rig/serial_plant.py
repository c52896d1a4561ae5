"""The real rig as a plant over a serial line: the rig protocol in COBS + CRC-16 frames.

``SerialPlant`` is ``pam-control serve --plant serial --rig /dev/ttyACM0 --baud 1000000``: a
microcontroller board (the reference firmware under ``firmware/``, or ``pam-control rig
--serial`` on a pty) on a USB serial port. The rules of the link (sequence numbers, fault latch,
watchdog, HOLD, link statistics) are :class:`server.rig.link.RigLinkPlant`'s, the same as over
UDP; this module adds the transport:

* pyserial opens and configures the port (raw, 8N1, the baud rate, exclusive); reads and writes
  then go straight to its file descriptor, which pyserial opens non-blocking, so a tick never
  waits on the line. By default a reader thread waits on the descriptor and stamps each chunk
  the moment it arrives (the serial counterpart of UDP's kernel receive timestamps): the round
  trip is then the line's, not the line's plus the wait for the next tick, and the phase lock of
  the live loop (``phase_nudge_ns``) can put the server's tick just after the measurements
  arrive, as over UDP. The tick itself only takes the chunks queued so far (``threaded=False``
  reads the descriptor in the tick instead). :class:`pam_control.serialframe.Deframer` cuts
  them into packets; garbage, cut frames and bad CRCs are counted (``frame_errors`` and its parts
  in ``link_stats``) and cost at most the bytes up to the next 0x00.
* The first write begins with a 0x00, which ends any partial frame the board holds.
* A write that the driver cannot take whole (the line is slower than the ticks) is a
  ``send_error``; the partial frame it leaves is ended by the next frame's leading delimiter
  (every frame is sent as ``0x00 + frame`` after an error), so the board loses one command,
  never two.
* Arrival times are the user-space time of the read that returned the bytes (``rtt_clock`` =
  ``"user"``): with the reader thread, within a scheduling latency of the arrival; without it,
  up to a tick late.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
from collections import deque
from collections.abc import Iterable
from typing import Any

from pam_control.plants.base import LinkStats
from pam_control.serialframe import BAUD_RATES, DEFAULT_BAUD, Deframer, encode_frame
from server.rig.link import DEFAULT_WATCHDOG_TICKS, RigLinkPlant

__all__ = ["BAUD_RATES", "DEFAULT_BAUD", "SerialPlant"]

# Bytes per read at most: 4 KiB is about 90 measurement frames, 20 ticks at 1 Mbaud.
_MAX_READ = 4096
# Chunks the reader thread queues at most (older ones are dropped beyond: a stalled loop).
_MAX_CHUNKS = 256


class SerialPlant(RigLinkPlant):
    """A rig speaking the rig protocol on the serial device ``rig``.

    Parameters
    ----------
    rig : str
        The device path (``/dev/ttyACM0``, ``/dev/ttyUSB0``, a pty's ``/dev/pts/N``).
    baud : int
        Line rate (bit/s), one of :data:`BAUD_RATES`.
    watchdog_ticks : int
        Ticks without a fresh measurement tolerated before :attr:`fault` is raised (>= 1).
    Ts : float
        Sample time (s); the rig's own period should match it.
    threaded : bool
        Stamp arrivals on a reader thread (default) rather than reading in the tick.

    Raises
    ------
    ValueError
        If ``rig`` is not an absolute path, ``baud`` is not supported, the device cannot be opened
        or configured, or ``watchdog_ticks`` < 1.
    """

    name = "serial"

    def __init__(
        self,
        rig: str,
        baud: int = DEFAULT_BAUD,
        watchdog_ticks: int = DEFAULT_WATCHDOG_TICKS,
        Ts: float = 0.005,
        threaded: bool = True,
    ) -> None:
        if not isinstance(rig, str) or not rig.startswith("/") or "\x00" in rig:
            raise ValueError(f"rig must be a device path such as /dev/ttyACM0 (got {rig!r})")
        if isinstance(baud, bool) or baud not in BAUD_RATES:
            raise ValueError(
                f"baud must be one of {', '.join(map(str, BAUD_RATES))} (got {baud!r})"
            )
        super().__init__(rig, watchdog_ticks, Ts)
        import serial  # pyserial: only a serial rig needs it

        try:
            self._port: Any = serial.Serial(
                rig,
                baudrate=baud,
                bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE,
                timeout=0,
                write_timeout=0,
                exclusive=True,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ValueError(f"rig {rig!r}: cannot open the serial port: {exc}") from None
        with contextlib.suppress(Exception):  # bytes queued before we came: stale, drop them
            self._port.reset_input_buffer()
        self._fd: int = self._port.fileno()
        os.set_blocking(self._fd, False)
        self.baud = int(baud)
        self._deframer = Deframer()
        self._closed = False
        self._resync = True  # the next frame starts with a 0x00 (first one, or after an error)
        self.rx_bytes = 0
        self.tx_bytes = 0
        self._rxq: deque[tuple[bytes, int]] = deque(maxlen=_MAX_CHUNKS)
        self._reader_errors = 0
        self._reader: threading.Thread | None = None
        if threaded:
            self._reader = threading.Thread(target=self._read_loop, name="serial-rx", daemon=True)
            self._reader.start()

    def _read_loop(self) -> None:
        fd = self._fd
        while not self._closed:
            try:
                ready, _, _ = select.select([fd], [], [], 0.1)
            except (OSError, ValueError):
                self._reader_errors += 1
                return  # closed under us
            if not ready:
                continue
            try:
                data = os.read(fd, _MAX_READ)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:  # EIO: the far end of a pty closed, an adapter unplugged
                self._reader_errors += 1
                time.sleep(0.05)
                continue
            if data:
                self._rxq.append((data, time.time_ns()))
            else:
                time.sleep(0.01)

    def _drain(self) -> Iterable[tuple[bytes, int]]:
        if self._closed:
            self.rx_errors += 1
            return ()
        if self._reader is not None:
            out: list[tuple[bytes, int]] = []
            q = self._rxq
            errs, self._reader_errors = self._reader_errors, 0
            self.rx_errors += errs
            for _ in range(_MAX_CHUNKS):
                try:
                    data, t_rx = q.popleft()
                except IndexError:
                    break
                self.rx_bytes += len(data)
                out += [(pkt, t_rx) for pkt in self._deframer.feed(data)]
            return out
        try:
            data = os.read(self._fd, _MAX_READ)
        except (BlockingIOError, InterruptedError):
            return ()
        except OSError:
            # EIO: the other end of a pty closed, a USB adapter unplugged. Counted; a later
            # read may succeed again (the emulator reopens its end).
            self.rx_errors += 1
            return ()
        if not data:
            return ()
        t_rx = time.time_ns()
        self.rx_bytes += len(data)
        return [(pkt, t_rx) for pkt in self._deframer.feed(data)]

    def _transmit(self, pkt: bytes) -> bool:
        if self._closed:
            return False
        frame = encode_frame(pkt)
        if self._resync:
            frame = b"\x00" + frame
        try:
            n = os.write(self._fd, frame)
        except OSError:  # EAGAIN (driver buffer full), EIO (unplugged)
            self._resync = True
            return False
        self.tx_bytes += n
        if n != len(frame):
            self._resync = True  # a partial frame on the line: end it before the next one
            return False
        self._resync = False
        return True

    def _transport_stats(self) -> LinkStats:
        d = self._deframer
        return {
            "transport": "serial",
            "baud": self.baud,
            "rx_bytes": self.rx_bytes,
            "tx_bytes": self.tx_bytes,
            "frames": d.frames,
            "frame_errors": d.errors,
            "crc_errors": d.crc_errors,
            "cobs_errors": d.cobs_errors,
            "short_frames": d.short_frames,
            "overflows": d.overflows,
            "discarded_bytes": d.discarded_bytes,
        }

    def close(self) -> None:
        """Close the port (idempotent). Reads and writes after this are counted errors."""
        if not self._closed:
            self._closed = True
            if self._reader is not None and self._reader is not threading.current_thread():
                self._reader.join(timeout=1.0)
            with contextlib.suppress(Exception):  # a vanished device: nothing left to release
                self._port.close()
