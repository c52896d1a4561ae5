"""A rig emulator: a simulated plant behind the rig protocol, on its own 5 ms clock.

``pam-control rig`` runs this so the whole real-rig path (``serve --plant udp``) can be tried
without hardware. It behaves as ``docs/rig-protocol.md`` asks hardware to behave:

* A clock thread sleeps to absolute deadlines every Ts. At each tick it applies the newest
  command received during the interval just ended (a rig writes its valve outputs as soon as a
  command arrives; the emulator treats the command as in force for the whole interval), advances
  the plant, samples theta and sends a measurement to the address the commands come from. It is
  not lock-stepped with the server: the two clocks have an arbitrary phase. A late wake-up sets
  the OVERRUN status bit; the simulated rig's time is its tick count (``catch_up`` replays the
  missed ticks' physics instead), so a stall of the host does not pass for rig behaviour.
* No valid command for ``timeout_ms`` of rig time -> its own safe state (both valves at u0,
  P0) with the HOLDING and CMD_TIMEOUT status bits, until commands come again. While a
  controller is talking to it, commands from any other address are refused.
* Fault injection: ``drop`` (probability per datagram, each direction), ``delay_ms`` (one-way
  latency, each direction), ``garbage`` (probability per tick of an extra malformed datagram),
  pause / resume (the link goes silent both ways, like a pulled cable; the plant keeps
  running and the command timeout fires), :meth:`RigEmulator.inject_status` (status bits such as
  SENSOR_FAULT on the next N measurements, as a rig holds a fault bit) and
  :meth:`RigEmulator.send_stray` (one extra measurement with a corrupt sequence number).

Emulator-only control datagrams (``PAMX`` + a JSON object, accepted from loopback only) pause,
resume, query status and change the fault settings at run time; real hardware need not know them.
The tick and datagram handlers take the time as an argument so tests can drive them with a fake
clock; :meth:`RigEmulator.start` runs them on real threads.
"""

from __future__ import annotations

import contextlib
import gc
import heapq
import ipaddress
import json
import math
import os
import random
import select
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from pam_control.plants.base import Plant
from pam_control.rigproto import (
    ECHO_AGE_NONE,
    MEASUREMENT_MAGIC,
    MEASUREMENT_SIZE,
    SEQ_MOD,
    STATUS_CMD_TIMEOUT,
    STATUS_EMULATED,
    STATUS_HOLDING,
    STATUS_HW_ESTOP,
    STATUS_OVERRUN,
    STATUS_SENSOR_FAULT,
    VERSION,
    Command,
    PacketError,
    decode_command,
    encode_measurement,
    seq_delta,
)
from pam_control.valves import U_MAX_V

__all__ = ["CONTROL_MAGIC", "RigEmulator", "control_request"]

#: Magic of the emulator-only control datagram (``PAMX`` + UTF-8 JSON object).
CONTROL_MAGIC = b"PAMX"
#: Status bits :meth:`RigEmulator.inject_status` may set, by name.
INJECTABLE_STATUS = {"sensor_fault": STATUS_SENSOR_FAULT, "hw_estop": STATUS_HW_ESTOP}

_Addr = tuple[Any, ...]


class RigEmulator:
    """A simulated plant behind the rig protocol.

    Parameters
    ----------
    plant : Plant
        The simulated rig (``twin`` or ``arx``); stepped once per tick with
        ``u = (u1 - u2) / 2`` (eq. 2 inverted).
    host, port : str, int
        UDP address to bind (port 0: any free port; see :attr:`address`).
    drop : float
        Probability in [0, 1) that a datagram is dropped, independently in each direction.
    delay_ms : float
        One-way latency added in each direction (ms), in [0, 1000].
    garbage : float
        Probability in [0, 1] per tick of sending an extra malformed datagram.
    timeout_ms : float
        Command timeout (ms of the rig's own time, i.e. ticks x Ts) after which the emulator
        holds on its own, in [1, 60000].
    seed : int or None
        Seed of the drop and garbage draws.
    catch_up : bool
        After a late wake-up, step the plant once per elapsed tick (the physics did not wait).
        Default False: the simulated rig's time is its tick count, so a stall of the host the
        emulator runs on pauses the simulated rig instead of making it lurch -- host hiccups do
        not masquerade as rig behaviour (use ``pause`` to emulate a stalled rig on purpose).
    log : callable
        Receives one line per state change (safe state, new controller, pause).
    """

    def __init__(
        self,
        plant: Plant,
        host: str = "127.0.0.1",
        port: int = 9870,
        *,
        drop: float = 0.0,
        delay_ms: float = 0.0,
        garbage: float = 0.0,
        timeout_ms: float = 50.0,
        seed: int | None = None,
        catch_up: bool = False,
        log: Callable[[str], None] | None = None,
        rt_priority: int = 0,
    ) -> None:
        self.plant = plant
        #: SCHED_FIFO priority of the clock and I/O threads where the process may have it (a
        #: rig's controller keeps its period whatever else the host runs); 0: off.
        self.rt_priority = int(rt_priority)
        self.catch_up = bool(catch_up)
        self.Ts = float(plant.Ts)
        self._period_ns = round(self.Ts * 1e9)
        self._set_faults(drop=drop, delay_ms=delay_ms, garbage=garbage, timeout_ms=timeout_ms)
        self._log = log or (lambda _msg: None)
        rng = random.Random(seed)
        # One generator per direction: the two run on different threads.
        self._rng_in = random.Random(rng.getrandbits(64))
        self._rng_out = random.Random(rng.getrandbits(64))
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
        family, _, _, _, sockaddr = infos[0]
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self._sock.bind(sockaddr)
        self._sock.setblocking(False)
        self.address: _Addr = self._sock.getsockname()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._delayed: list[tuple[int, int, str, Any, Any]] = []  # (due_ns, n, kind, item, addr)
        self._delayed_n = 0

        self._t0_ns: int | None = None
        self._k = 0  # simulated ticks done: the rig's own time, Ts each
        self._meas_seq = 0
        self._cmd: Command | None = None
        self._cmd_rx_ns = 0  # wall clock, for echo_age_us
        self._cmd_rx_k = 0  # rig time, for the command timeout
        self._peer: _Addr | None = None
        self._safe = True  # no command yet: holding at P0
        self._paused = False
        self._overrun_flag = False
        self._inject_bits = 0  # status bits OR-ed into the next _inject_left measurements
        self._inject_left = 0
        self._strays: list[int] = []  # seq offsets of extra measurements for the next tick
        self._u = 0.0
        self._theta = math.nan  # not read here: a read may draw sensor noise, shifting its sequence
        self.stats: dict[str, int] = dict.fromkeys(
            (
                "ticks",
                "overruns",
                "late_max_us",
                "late_over_1ms",
                "late_over_10ms",
                "cmd_rx",
                "cmd_accepted",
                "cmd_dropped",
                "cmd_malformed",
                "cmd_foreign",
                "cmd_stale",
                "cmd_ignored_paused",
                "meas_sent",
                "meas_dropped",
                "garbage_sent",
                "strays_sent",
                "send_errors",
                "safe_entries",
                "control_rx",
            ),
            0,
        )

    # -- settings ------------------------------------------------------------------------------

    def _set_faults(
        self,
        drop: float | None = None,
        delay_ms: float | None = None,
        garbage: float | None = None,
        timeout_ms: float | None = None,
    ) -> None:
        if drop is not None:
            _check("drop", drop, 0.0, 1.0, hi_open=True)
            self.drop = float(drop)
        if delay_ms is not None:
            _check("delay_ms", delay_ms, 0.0, 1000.0)
            self.delay_ms = float(delay_ms)
        if garbage is not None:
            _check("garbage", garbage, 0.0, 1.0)
            self.garbage = float(garbage)
        if timeout_ms is not None:
            _check("timeout_ms", timeout_ms, 1.0, 60000.0)
            self.timeout_ms = float(timeout_ms)

    def set_faults(self, **kw: float) -> None:
        """Change ``drop``, ``delay_ms``, ``garbage`` or ``timeout_ms`` at run time (validated)."""
        with self._lock:
            self._set_faults(**kw)

    def pause(self) -> None:
        """Go silent both ways, as if the cable were pulled; the plant keeps running."""
        with self._lock:
            if not self._paused:
                self._paused = True
                self._log("paused: the link is silent both ways")

    def resume(self) -> None:
        """Answer again after :meth:`pause`."""
        with self._lock:
            if self._paused:
                self._paused = False
                self._log("resumed")

    def inject_status(self, bits: int, packets: int) -> None:
        """Set status ``bits`` in the next ``packets`` measurements (a rig's fault, held).

        Parameters
        ----------
        bits : int
            Any of SENSOR_FAULT (0x04) and HW_ESTOP (0x08).
        packets : int
            How many measurements carry them, in [1, 10000] (the protocol asks a rig to hold a
            fault bit for at least 3).

        Raises
        ------
        ValueError
            Naming the argument and its allowed values.
        """
        allowed = STATUS_SENSOR_FAULT | STATUS_HW_ESTOP
        if isinstance(bits, bool) or not isinstance(bits, int) or not bits or bits & ~allowed:
            raise ValueError(f"bits must be sensor_fault and/or hw_estop (got {bits!r})")
        if isinstance(packets, bool) or not isinstance(packets, int) or not 1 <= packets <= 10000:
            raise ValueError(f"packets must be an integer in [1, 10000] (got {packets!r})")
        with self._lock:
            self._inject_bits = bits
            self._inject_left = packets

    def send_stray(self, offset: int) -> None:
        """At the next tick, send one extra measurement whose seq is the genuine one + ``offset``.

        It carries the genuine packet's theta and status and goes out right after it: a
        datagram with a corrupt sequence number, which must not derail the server's sequence.
        The emulator's own sequence is not changed.

        Raises
        ------
        ValueError
            If ``offset`` is not a non-zero integer with ``|offset| < 2**31``.
        """
        ok = isinstance(offset, int) and not isinstance(offset, bool)
        if not ok or offset == 0 or abs(offset) >= 2**31:
            msg = f"offset must be a non-zero integer, |offset| < 2**31 (got {offset!r})"
            raise ValueError(msg)
        with self._lock:
            self._strays.append(offset)

    def status(self) -> dict[str, Any]:
        """State, counters and fault settings (JSON-ready)."""
        with self._lock:
            return self._status_locked()

    def _status_locked(self) -> dict[str, Any]:
        state = "paused" if self._paused else ("safe" if self._safe else "running")
        peer = None if self._peer is None else f"{self._peer[0]}:{self._peer[1]}"
        return {
            "state": state,
            "safe": self._safe,
            "plant": self.plant.name,
            "address": f"{self.address[0]}:{self.address[1]}",
            "peer": peer,
            "k": self._k,
            "theta_deg": self._theta,
            "u_v": self._u,
            "load_kg": self.plant.load_kg,
            "drop": self.drop,
            "delay_ms": self.delay_ms,
            "garbage": self.garbage,
            "timeout_ms": self.timeout_ms,
            **self.stats,
        }

    # -- the tick (clock thread, or a test with a fake clock) ----------------------------------

    def tick(self, now_ns: int, steps: int = 1) -> None:
        """One rig tick at time ``now_ns``: apply the command in force, step, sample, send.

        Parameters
        ----------
        now_ns : int
            The tick's time (ns, monotonic).
        steps : int
            Ticks elapsed since the previous call (more than one after a late wake-up): counted
            as overruns; the plant takes that many steps only with ``catch_up``.
        """
        out: list[tuple[bytes, _Addr]] = []
        with self._lock:
            if self._t0_ns is None:
                self._t0_ns = now_ns
            self.stats["ticks"] += 1
            if steps > 1:
                self.stats["overruns"] += steps - 1
                self._overrun_flag = True
            cmd = self._cmd
            timed_out = cmd is None or self._cmd_age_ms() > self.timeout_ms
            status = STATUS_EMULATED
            if timed_out:
                if not self._safe:
                    self._safe = True
                    self.stats["safe_entries"] += 1
                    self._log(f"safe state: no command for {self.timeout_ms:g} ms, holding at P0")
                u = 0.0
                status |= STATUS_HOLDING | STATUS_CMD_TIMEOUT
            else:
                assert cmd is not None
                if cmd.hold:
                    u = 0.0
                    status |= STATUS_HOLDING
                else:
                    u = 0.5 * (cmd.u1_v - cmd.u2_v)
                    u = U_MAX_V if u > U_MAX_V else (-U_MAX_V if u < -U_MAX_V else u)
            n = steps if self.catch_up else 1
            if self._k > 0:
                for _ in range(n):
                    self.plant.write(u)
            self._k += n
            self._u = u
            theta = float(self.plant.read())
            self._theta = theta
            if self._paused or self._peer is None:
                return
            if self._overrun_flag:
                status |= STATUS_OVERRUN
                self._overrun_flag = False
            if self._inject_left > 0:
                status |= self._inject_bits
                self._inject_left -= 1
            self._meas_seq = (self._meas_seq + 1) % SEQ_MOD
            if cmd is None:
                echo, age = 0, ECHO_AGE_NONE
            else:
                echo = cmd.seq
                age = min(max(0, (now_ns - self._cmd_rx_ns) // 1000), ECHO_AGE_NONE - 1)
            t_us = (now_ns - self._t0_ns) // 1000
            pkt = encode_measurement(self._meas_seq, echo, age, t_us, theta, status)
            peer = self._peer
            if self.garbage > 0.0 and self._rng_out.random() < self.garbage:
                out.append((self._garbage_packet(pkt), peer))
                self.stats["garbage_sent"] += 1
            if self.drop > 0.0 and self._rng_out.random() < self.drop:
                self.stats["meas_dropped"] += 1
            else:
                out.append((pkt, peer))
            for off in self._strays:
                seq = (self._meas_seq + off) % SEQ_MOD
                out.append((encode_measurement(seq, echo, age, t_us, theta, status), peer))
                self.stats["strays_sent"] += 1
            self._strays.clear()
            delay_ns = round(self.delay_ms * 1e6)
            if delay_ns > 0:
                for p, a in out:
                    self._push(now_ns + delay_ns, "out", p, a)
                out = []
        for p, a in out:
            self._sendto(p, a)
        if self.delay_ms > 0.0:
            self._wake()

    def _cmd_age_ms(self) -> float:
        """Rig time since the command in force was accepted (ms): whole ticks x Ts."""
        return (self._k - self._cmd_rx_k) * self.Ts * 1e3

    def _garbage_packet(self, good: bytes) -> bytes:
        rng = self._rng_out
        kind = rng.randrange(4)
        if kind == 0:  # truncated
            return good[: rng.randrange(MEASUREMENT_SIZE)]
        if kind == 1:  # random bytes of a random length
            return rng.randbytes(rng.randrange(1, 3 * MEASUREMENT_SIZE))
        if kind == 2:  # a future version
            return MEASUREMENT_MAGIC + bytes([VERSION + 1]) + good[5:]
        return good + b"\x00"  # too long

    # -- datagrams (I/O thread, or a test) -----------------------------------------------------

    def handle_datagram(self, data: bytes, addr: _Addr, now_ns: int) -> bytes | None:
        """Handle one received datagram at ``now_ns``; return a reply for control datagrams."""
        if data[:4] == CONTROL_MAGIC:
            return self._control(data[4:], addr)
        with self._lock:
            self.stats["cmd_rx"] += 1
            if self._paused:
                self.stats["cmd_ignored_paused"] += 1
                return None
            if self.drop > 0.0 and self._rng_in.random() < self.drop:
                self.stats["cmd_dropped"] += 1
                return None
            try:
                cmd = decode_command(data)
            except PacketError:
                self.stats["cmd_malformed"] += 1
                return None
            delay_ns = round(self.delay_ms * 1e6)
            if delay_ns > 0:
                self._push(now_ns + delay_ns, "in", cmd, addr)
                return None
            self._accept_locked(cmd, addr, now_ns)
        return None

    def _accept_locked(self, cmd: Command, addr: _Addr, now_ns: int) -> None:
        cur = self._cmd
        live = cur is not None and self._cmd_age_ms() <= self.timeout_ms
        if live and addr != self._peer:
            self.stats["cmd_foreign"] += 1  # another controller while one is talking to us
            return
        if live and cur is not None and seq_delta(cmd.seq, cur.seq) <= 0:
            self.stats["cmd_stale"] += 1
            return
        if addr != self._peer:
            self._log(f"commands from {addr[0]}:{addr[1]}")
            self._peer = addr
        if self._safe:
            self._safe = False
            self._log("commands arriving: following them")
        self._cmd = cmd
        self._cmd_rx_ns = now_ns
        self._cmd_rx_k = self._k
        self.stats["cmd_accepted"] += 1

    def _control(self, body: bytes, addr: _Addr) -> bytes | None:
        try:
            loopback = ipaddress.ip_address(str(addr[0]).split("%")[0]).is_loopback
        except ValueError:
            loopback = False
        if not loopback:
            return None  # emulator control only from this machine
        self.stats["control_rx"] += 1
        reply: dict[str, Any]
        try:
            req = json.loads(body.decode("utf-8"))
            if not isinstance(req, dict):
                raise ValueError("the control datagram must be a JSON object")
            op = req.get("op")
            if op == "pause":
                self.pause()
            elif op == "resume":
                self.resume()
            elif op == "set":
                kw = {k: req[k] for k in ("drop", "delay_ms", "garbage", "timeout_ms") if k in req}
                self.set_faults(**kw)
            elif op == "load":
                with self._lock:
                    self.plant.set_load(req.get("kg"))  # type: ignore[arg-type]
            elif op == "reset":
                with self._lock:
                    self.plant.reset()  # back to rest: for repeatable experiments
            elif op == "fault":
                names = req.get("bits")
                if not isinstance(names, list) or not all(
                    isinstance(n, str) and n in INJECTABLE_STATUS for n in names
                ):
                    raise ValueError(f"bits must be a list of {sorted(INJECTABLE_STATUS)}")
                bits = 0
                for n in names:
                    bits |= INJECTABLE_STATUS[n]
                self.inject_status(bits, req.get("packets", 3))
            elif op == "stray":
                self.send_stray(req.get("offset"))  # type: ignore[arg-type]
            elif op != "status":
                raise ValueError(
                    "op must be pause, resume, set, load, reset, fault, stray or status "
                    f"(got {op!r})"
                )
            reply = {"ok": True, "status": self.status()}
        except (ValueError, TypeError, UnicodeDecodeError) as exc:
            reply = {"ok": False, "error": str(exc)}
        return CONTROL_MAGIC + json.dumps(reply, default=str).encode()

    def release_due(self, now_ns: int) -> int | None:
        """Deliver delayed datagrams due by ``now_ns``; return the next due time (ns) or None."""
        out: list[tuple[bytes, _Addr]] = []
        with self._lock:
            while self._delayed and self._delayed[0][0] <= now_ns:
                due, _, kind, item, addr = heapq.heappop(self._delayed)
                if kind == "in":
                    self._accept_locked(item, addr, due)
                else:
                    out.append((item, addr))
            nxt = self._delayed[0][0] if self._delayed else None
        for p, a in out:
            self._sendto(p, a)
        return nxt

    def _push(self, due_ns: int, kind: str, item: Any, addr: _Addr) -> None:
        self._delayed_n += 1
        heapq.heappush(self._delayed, (due_ns, self._delayed_n, kind, item, addr))

    def _sendto(self, pkt: bytes, addr: _Addr) -> None:
        try:
            self._sock.sendto(pkt, addr)
            ok = True
        except OSError:
            ok = False
        good = len(pkt) == MEASUREMENT_SIZE and pkt[:4] == MEASUREMENT_MAGIC and pkt[4] == VERSION
        if ok and not good:
            return  # injected garbage: counted when it was made
        with self._lock:
            self.stats["meas_sent" if ok else "send_errors"] += 1

    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            self._wake_w.send(b"\0")

    # -- threads -------------------------------------------------------------------------------

    def start(self) -> None:
        """Start the clock thread and the I/O thread."""
        gc.freeze()  # start-up garbage out of the collector's way: no multi-ms pauses later
        for target, name in ((self._clock_loop, "rig-clock"), (self._io_loop, "rig-io")):
            t = threading.Thread(target=self._realtime, args=(target,), name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        """Stop the threads and close the socket (idempotent)."""
        self._stop.set()
        self._wake()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        for s in (self._sock, self._wake_r, self._wake_w):
            s.close()

    def _realtime(self, target: Callable[[], None]) -> None:
        """Run ``target`` in this thread at SCHED_FIFO ``rt_priority`` where permitted."""
        if self.rt_priority > 0:
            try:  # pid 0: this thread only (Linux)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))
            except (AttributeError, OSError) as exc:
                self._log(f"rt priority {self.rt_priority} not applied: {exc}")
        target()

    def _clock_loop(self) -> None:
        period = self._period_ns
        deadline = time.monotonic_ns()
        while not self._stop.is_set():
            now = time.monotonic_ns()
            if now < deadline:
                time.sleep((deadline - now) * 1e-9)
                continue
            steps = 1 + (now - deadline) // period
            late_us = (now - deadline) // 1000
            # Single writer; readers take a copy under the lock.
            if late_us > self.stats["late_max_us"]:
                self.stats["late_max_us"] = late_us
            if late_us > 1000:
                self.stats["late_over_1ms"] += 1
                if late_us > 10_000:
                    self.stats["late_over_10ms"] += 1
            self.tick(deadline + (steps - 1) * period, steps)
            deadline += steps * period

    def _io_loop(self) -> None:
        sock = self._sock
        nxt: int | None = None
        while not self._stop.is_set():
            timeout = 0.1
            if nxt is not None:
                timeout = max(0.0, min(timeout, (nxt - time.monotonic_ns()) * 1e-9))
            try:
                ready, _, _ = select.select([sock, self._wake_r], [], [], timeout)
            except (OSError, ValueError):
                return  # closed under us: stopping
            if self._wake_r in ready:
                try:
                    while self._wake_r.recv(512):
                        pass
                except OSError:
                    pass
            if sock in ready:
                for _ in range(256):
                    try:
                        data, addr = sock.recvfrom(2048)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        continue  # an ICMP error from a vanished peer: consumed, go on
                    reply = self.handle_datagram(data, addr, time.monotonic_ns())
                    if reply is not None:
                        with contextlib.suppress(OSError):
                            sock.sendto(reply, addr)
            nxt = self.release_due(time.monotonic_ns())


def _check(name: str, v: object, lo: float, hi: float, hi_open: bool = False) -> None:
    ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    if ok:
        assert isinstance(v, int | float)
        ok = lo <= v < hi if hi_open else lo <= v <= hi
    if not ok:
        raise ValueError(f"{name} must be in [{lo:g}, {hi:g}{')' if hi_open else ']'} (got {v!r})")


def control_request(
    address: tuple[str, int], op: str, timeout_s: float = 1.0, **fields: Any
) -> dict[str, Any]:
    """Send an emulator control datagram and wait for its reply (a helper for tests and scripts).

    Parameters
    ----------
    address : (host, port)
        The emulator.
    op : {"pause", "resume", "status", "set", "load", "reset", "fault", "stray"}
        What to do; ``set`` takes ``drop``, ``delay_ms``, ``garbage``, ``timeout_ms``; ``load``
        takes ``kg``; ``reset`` puts the simulated plant back at rest (its initial state);
        ``fault`` takes ``bits`` (a list of ``"sensor_fault"``, ``"hw_estop"``) and ``packets``
        (default 3); ``stray`` takes ``offset`` (see :meth:`RigEmulator.send_stray`).
    timeout_s : float
        How long to wait for the reply (s).

    Returns
    -------
    dict
        ``{"ok": True, "status": {...}}`` or ``{"ok": False, "error": "..."}``.

    Raises
    ------
    TimeoutError
        If no reply comes in time.
    """
    infos = socket.getaddrinfo(address[0], address[1], type=socket.SOCK_DGRAM)
    family, _, _, _, sockaddr = infos[0]
    with socket.socket(family, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout_s)
        s.connect(sockaddr)
        s.send(CONTROL_MAGIC + json.dumps({"op": op, **fields}).encode())
        deadline = time.monotonic() + timeout_s
        while True:
            data = s.recv(65536)
            if data[:4] == CONTROL_MAGIC:
                out: dict[str, Any] = json.loads(data[4:])
                return out
            if time.monotonic() > deadline:
                raise TimeoutError("no reply from the rig emulator")
