"""``pam-control rig``: the rig emulator on the command line (registered by entry point).

Runs a simulated plant behind the UDP rig protocol until SIGINT / SIGTERM. SIGUSR1 pauses the link
(silent both ways), SIGUSR2 resumes it. The first line printed names the bound address, so a
script can start it with ``--port 0`` and read the port back.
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
        help="a rig emulator speaking the UDP rig protocol (for serve --plant udp)",
        description="A simulated rig behind the UDP rig protocol (docs/rig-protocol.md), on "
        "its own 5 ms clock, with fault injection. SIGUSR1 pauses the link, SIGUSR2 resumes.",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument(
        "--port", type=bounded_int(0, 65535), default=9870, help="UDP port [0, 65535]; 0: any"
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
        "--duration",
        type=bounded_float(0.0, lo_open=True),
        default=None,
        help="stop after this many seconds (default: run until interrupted)",
    )
    p.set_defaults(func=_rig)


def _rig(args: argparse.Namespace) -> int:
    from pam_control.plants.registry import make_plant

    from .rig_emulator import RigEmulator

    kwargs: dict[str, Any] = {}
    if args.noise_deg is not None:
        kwargs["noise_std_deg"] = args.noise_deg
    try:
        plant = make_plant(args.plant, load_kg=args.load_kg, seed=args.seed, **kwargs)
    except TypeError as exc:
        raise ArgError(f"--plant {args.plant}: {exc}") from None

    def log(msg: str) -> None:
        print(f"[rig {time.strftime('%H:%M:%S')}] {msg}", flush=True)

    try:
        emu = RigEmulator(
            plant,
            args.host,
            args.port,
            drop=args.drop,
            delay_ms=args.delay_ms,
            garbage=args.garbage,
            timeout_ms=args.timeout_ms,
            seed=args.seed,
            catch_up=args.catch_up,
            log=log,
        )
    except OSError as exc:
        raise ArgError(f"--host/--port: cannot bind udp {args.host}:{args.port}: {exc}") from None
    host, port = emu.address[0], emu.address[1]
    print(
        f"rig emulator ({args.plant} plant) on udp://{host}:{port}: Ts {emu.Ts * 1e3:g} ms, "
        f"command timeout {args.timeout_ms:g} ms, drop {args.drop:g}, delay {args.delay_ms:g} ms"
        f" -- serve with: pam-control serve --plant udp --rig {host}:{port}",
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
