"""``pam-control rig``: the rig emulator on the command line (registered by entry point).

Runs a simulated plant behind the UDP rig protocol (or, with ``--serial``, its serial transport on
a pty or a device) until SIGINT / SIGTERM. SIGUSR1 pauses the link (silent both ways), SIGUSR2
resumes it. The first line printed names the bound address (with ``--serial`` the device, then
``control udp://HOST:PORT``), so a script can start it with ``--port 0`` and read them back.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from typing import Any

from pam_control.cli import ArgError, bounded_float, bounded_int
from pam_control.names import PLANTS

__all__ = ["register_rig"]


def register_rig(sub: Any) -> None:
    """Add the ``rig`` sub-command to the ``pam-control`` parser."""
    p: argparse.ArgumentParser = sub.add_parser(
        "rig",
        help="a rig emulator speaking the rig protocol over UDP or serial (for serve --plant "
        "udp / serial)",
        description="A simulated rig behind the rig protocol (docs/rig-protocol.md), over UDP or "
        "(--serial) in COBS frames on a pty or a serial device, on its own 5 ms clock, with fault "
        "injection. SIGUSR1 pauses the link, SIGUSR2 resumes.",
    )
    p.add_argument(
        "--serial",
        nargs="?",
        const="pty",
        default=None,
        metavar="DEVICE",
        help="speak the serial transport: on a new pty (no DEVICE; its path is printed) or on "
        "DEVICE; --host/--port are then the loopback control socket (--port default 0)",
    )
    p.add_argument(
        "--baud",
        type=bounded_int(300, 4_000_000),
        default=1_000_000,
        help="line rate with --serial DEVICE, bit/s (default 1000000; a pty has none)",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument(
        "--port",
        type=bounded_int(0, 65535),
        default=None,
        help="UDP port [0, 65535]; 0: any (default 9870; with --serial 0)",
    )
    p.add_argument("--plant", choices=PLANTS, default="twin", help="simulated rig")
    p.add_argument(
        "--drop",
        type=bounded_float(0.0, 1.0, hi_open=True),
        default=0.0,
        help="probability a datagram is dropped, each direction [0, 1)",
    )
    p.add_argument(
        "--delay-ms",
        type=bounded_float(0.0, 1000.0),
        default=0.0,
        help="one-way latency added in each direction, ms [0, 1000]",
    )
    p.add_argument(
        "--garbage",
        type=bounded_float(0.0, 1.0),
        default=0.0,
        help="probability per tick of an extra malformed datagram [0, 1]",
    )
    p.add_argument(
        "--timeout-ms",
        type=bounded_float(1.0, 60000.0),
        default=50.0,
        help="hold at P0 when no command came for this long, ms [1, 60000] (default 50)",
    )
    p.add_argument(
        "--load-kg", type=bounded_float(0.0, 20.0), default=0.0, help="load mass, kg [0, 20]"
    )
    p.add_argument(
        "--plant-noise-deg",
        "--noise-deg",  # the older spelling; --noise-deg elsewhere is the observer's field
        dest="noise_deg",
        type=bounded_float(0.0, 10.0),
        default=None,
        help="potentiometer noise std, deg [0, 10] (default: the plant's own, 0.05)",
    )
    p.add_argument(
        "--catch-up",
        action="store_true",
        help="after a late wake-up, step the physics once per missed tick (default: the "
        "simulated rig's time is its tick count, so a host stall pauses it)",
    )
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=0, help="seed of the draws")
    p.add_argument(
        "--rt-priority",
        type=bounded_int(0, 99),
        default=10,
        help="SCHED_FIFO priority of the emulator's clock and I/O threads where permitted (a "
        "rig keeps its period whatever the host runs) [0, 99]; 0: off (default 10)",
    )
    p.add_argument(
        "--wiring",
        choices=("normal", "inverted-theta", "inverted-valves", "stuck-sensor"),
        default="normal",
        help="a rig wired wrong in one known way (what commissioning and the live guard catch)",
    )
    p.add_argument(
        "--input-gain",
        type=bounded_float(0.05, 5.0),
        default=1.0,
        help="scale the valves' effect (0.65: a rig 35 %% weaker than the model) [0.05, 5]",
    )
    p.add_argument(
        "--dead-time-ms",
        type=bounded_float(0.0, 200.0),
        default=0.0,
        help="extra input dead time of the simulated rig, ms [0, 200] (whole ticks of 5 ms)",
    )
    p.add_argument(
        "--duration",
        type=bounded_float(0.0, lo_open=True),
        default=None,
        help="stop after this many seconds (default: run until interrupted)",
    )
    p.set_defaults(func=_rig)


def _rewire(plant: Any, wiring: str, input_gain: float, dead_time_ms: float) -> Any:
    """``plant`` with the emulated rig's wiring fault, input gain and extra dead time."""
    from pam_control.plants.rigfaults import InputDelay, InvertInput, InvertTheta, StuckSensor
    from pam_control.plants.wrappers import InputGain

    if dead_time_ms > 0.0:
        plant = InputDelay(plant, round(dead_time_ms / 1e3 / plant.Ts))
    if input_gain != 1.0:
        plant = InputGain(plant, input_gain)
    if wiring == "inverted-theta":
        plant = InvertTheta(plant)
    elif wiring == "inverted-valves":
        plant = InvertInput(plant)
    elif wiring == "stuck-sensor":
        plant = StuckSensor(plant)
    return plant


def _rig(args: argparse.Namespace) -> int:
    from pam_control.plants.registry import make_plant
    from server.rig.emulator import RigEmulator

    kwargs: dict[str, Any] = {}
    if args.noise_deg is not None:
        kwargs["noise_std_deg"] = args.noise_deg
    try:
        plant = make_plant(args.plant, load_kg=args.load_kg, seed=args.seed, **kwargs)
    except TypeError as exc:
        raise ArgError(f"--plant {args.plant}: {exc}") from None
    plant = _rewire(plant, args.wiring, args.input_gain, args.dead_time_ms)

    def log(msg: str) -> None:
        print(f"[rig {time.strftime('%H:%M:%S')}] {msg}", flush=True)

    faults: dict[str, Any] = {
        "drop": args.drop,
        "delay_ms": args.delay_ms,
        "garbage": args.garbage,
        "timeout_ms": args.timeout_ms,
        "seed": args.seed,
        "catch_up": args.catch_up,
        "log": log,
        "rt_priority": args.rt_priority,
    }
    emu: RigEmulator
    if args.serial is not None:
        from server.rig.serial import SerialRigEmulator

        if args.host not in ("127.0.0.1", "localhost"):
            raise ArgError("--host: with --serial the control socket is on 127.0.0.1 only")
        device = None if args.serial == "pty" else args.serial
        try:
            emu = SerialRigEmulator(
                plant,
                device,
                baud=args.baud,
                control_port=args.port if args.port is not None else 0,
                **faults,
            )
        except Exception as exc:  # no pty, a device that cannot be opened
            raise ArgError(f"--serial {args.serial}: {exc}") from None
        dev = emu.device
        host, port = emu.address[0], emu.address[1]
        print(
            f"rig emulator ({args.plant} plant) on serial {dev} (control udp://{host}:{port}): "
            f"Ts {emu.Ts * 1e3:g} ms, command timeout {args.timeout_ms:g} ms, COBS + CRC-16 "
            f"frames -- serve with: pam-control serve --plant serial --rig {dev}",
            flush=True,
        )
    else:
        port = args.port if args.port is not None else 9870
        try:
            emu = RigEmulator(plant, args.host, port, **faults)
        except OSError as exc:
            raise ArgError(f"--host/--port: cannot bind udp {args.host}:{port}: {exc}") from None
        host, port = emu.address[0], emu.address[1]
        print(
            f"rig emulator ({args.plant} plant) on udp://{host}:{port}: Ts {emu.Ts * 1e3:g} ms, "
            f"command timeout {args.timeout_ms:g} ms, drop {args.drop:g}, delay {args.delay_ms:g}"
            f" ms -- serve with: pam-control serve --plant udp --rig {host}:{port}",
            flush=True,
        )
    done = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        if signum == signal.SIGUSR1:
            emu.pause()
        elif signum == signal.SIGUSR2:
            emu.resume()
        else:
            done.set()

    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1, signal.SIGUSR2):
        signal.signal(s, on_signal)
    # The clock thread must not wait 5 ms for the GIL behind the I/O thread.
    sys.setswitchinterval(0.0005)
    emu.start()
    try:
        done.wait(args.duration)
    finally:
        emu.stop()
    st = emu.stats
    print(
        f"rig emulator stopped: {st['ticks']} ticks, {st['overruns']} overruns, "
        f"{st['cmd_accepted']} commands, {st['meas_sent']} measurements, "
        f"{st['safe_entries']} safe-state entries",
        flush=True,
    )
    return 0
