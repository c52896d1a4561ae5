"""The ``pam-control`` command.

Offline commands live here (``simulate``, ``table3``, ``trend``, ``sweep``, ``identify``).
Commands that need the server (``serve``, ``rig``, ``runs``) are registered by other packages
through the ``pam_control.commands`` entry-point group -- each entry point is a function
``register(subparsers) -> None`` that adds a sub-parser with ``set_defaults(func=handler)``,
``handler(args) -> int`` -- so this package never imports the server.

Bad arguments exit with status 2 and one line naming the argument and its bounds.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from importlib.metadata import entry_points
from typing import Any, NoReturn

__all__ = ["ArgError", "bounded_float", "bounded_int", "build_parser", "main"]


class ArgError(Exception):
    """A command-line argument is out of bounds (raised inside handlers; exit status 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def bounded_float(
    lo: float | None = None, hi: float | None = None, lo_open: bool = False, hi_open: bool = False
) -> Callable[[str], float]:
    """An argparse ``type`` for a finite float within bounds; the message states them."""
    lo_b = "(" if lo_open else "["
    hi_b = ")" if hi_open else "]"
    desc = f"a number in {lo_b}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}{hi_b}"

    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {desc}") from None
        ok = math.isfinite(v)
        if ok and lo is not None:
            ok = v > lo if lo_open else v >= lo
        if ok and hi is not None:
            ok = v < hi if hi_open else v <= hi
        if not ok:
            raise argparse.ArgumentTypeError(f"{text} is not {desc}")
        return v

    return conv


def bounded_int(lo: int, hi: int) -> Callable[[str], int]:
    """An argparse ``type`` for an integer in ``[lo, hi]``."""

    def conv(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not an integer in [{lo}, {hi}]"
            ) from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{v} is not an integer in [{lo}, {hi}]")
        return v

    return conv


def grid(text: str) -> list[float]:
    """Parse ``LO:HI:N`` into N evenly spaced values (N in [1, 1000]), or a single number."""
    parts = text.split(":")
    try:
        if len(parts) == 1:
            v = float(parts[0])
            if not math.isfinite(v):
                raise ValueError
            return [v]
        if len(parts) != 3:
            raise ValueError
        lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not LO:HI:N (N an integer)") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or not 1 <= n <= 1000:
        raise argparse.ArgumentTypeError(f"{text!r}: LO, HI finite and N in [1, 1000]")
    if n == 1:
        return [lo]
    return [lo + (hi - lo) * i / (n - 1) for i in range(n)]


_FREQ = bounded_float(0.01, 5.0)
_REF_KINDS = ("pure-sine", "mixed-sine", "step", "square", "triangle", "chirp", "constant")


def _add_common_run_args(p: argparse.ArgumentParser, plants: Sequence[str]) -> None:
    p.add_argument("--plant", choices=plants, default="arx", help="simulated rig (default arx)")
    p.add_argument("--controller", choices=("asmc", "smc"), default="asmc")
    p.add_argument("--reference", choices=_REF_KINDS, default="pure-sine")
    p.add_argument("--freq", type=_FREQ, default=0.1, help="reference frequency, Hz [0.01, 5]")
    p.add_argument("--mode", choices=("paper", "safe"), default="paper")
    p.add_argument(
        "--load-kg", type=bounded_float(0.0, 20.0), default=0.0, help="load mass, kg [0, 20]"
    )
    p.add_argument(
        "--load-at",
        type=bounded_float(0.0),
        default=None,
        help="time of the load step, s (default: load present from the start)",
    )
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=0)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from .controllers import TABLE2_GAINS, ControllerConfig, GainError, SlidingModeController
    from .experiments import make_plant
    from .references import Reference, ReferenceError
    from .simulate import simulate

    base = TABLE2_GAINS[args.controller]
    try:
        cfg = ControllerConfig(
            kind=args.controller,
            k_sw=base.k_sw if args.k_sw is None else args.k_sw,
            alpha=base.alpha if args.alpha is None else args.alpha,
            phi=base.phi if args.phi is None else args.phi,
            mode=args.mode,
            boundary_layer=args.boundary_layer,
        )
        ref = Reference(args.reference, args.amplitude, args.freq)
    except (GainError, ReferenceError) as exc:
        raise ArgError(f"argument --{exc.field.replace('_', '-')}: {exc}") from None
    if ref.peak_deg > 90.0:
        raise ArgError(f"argument --amplitude: peak {ref.peak_deg:g} deg exceeds 90 deg")
    at_start = args.load_at is None
    plant = make_plant(args.plant, load_kg=args.load_kg if at_start else 0.0, seed=args.seed)
    events = [] if at_start else [(args.load_at, args.load_kg)]
    tr = simulate(plant, SlidingModeController(cfg), ref, args.duration, events)
    tr.to_csv(args.out)
    with_nan = {k: v for k, v in tr.metrics(min(ref.period_s, args.duration / 2)).items()}
    print(
        f"wrote {len(tr)} ticks to {args.out}; steady-state RMSE {with_nan['rmse_deg']:.3f} deg, "
        f"max|e| {with_nan['max_abs_e_deg']:.3f} deg (t >= {with_nan['window_start_s']:g} s)"
    )
    return 0


def _cmd_table3(args: argparse.Namespace) -> int:
    from .experiments import format_error_split, format_table3, run_table3

    if args.boundary_layer is not None and args.mode != "safe":
        raise ArgError("argument --boundary-layer: acts in safe mode only (add --mode safe)")
    recs = run_table3(
        plant=args.plant,
        mode=args.mode,
        duration_s=args.duration,
        seed=args.seed,
        boundary_layer=args.boundary_layer,
    )
    print(format_table3(recs))
    if args.split:
        print()
        print(format_error_split(recs))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(recs, fh, indent=1, default=_json_default)
    if args.csv:
        import csv

        with open(args.csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(recs[0]), lineterminator="\n")
            w.writeheader()
            w.writerows(recs)
    return 0


def _cmd_trend(args: argparse.Namespace) -> int:
    from .experiments import format_trend_study, trend_study

    recs = trend_study(duration_s=args.duration, seed=args.seed, mode=args.mode)
    print(format_trend_study(recs))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(recs, fh, indent=1, default=_json_default)
    return 0


def _json_default(o: Any) -> Any:
    if hasattr(o, "item"):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _cmd_sweep(args: argparse.Namespace) -> int:
    from .controllers import ControllerConfig, GainError
    from .experiments import sweep
    from .references import Reference, ReferenceError

    phi = args.phi if args.phi is not None else [0.04]
    if args.controller == "smc":
        phi = phi[:1]
    try:
        ref = Reference(args.reference, args.amplitude, args.freq)
        for ks in args.k_sw:
            ControllerConfig(k_sw=ks)
        for al in args.alpha:
            ControllerConfig(alpha=al)
        for ph in phi:
            ControllerConfig(phi=ph)
    except (GainError, ReferenceError) as exc:
        raise ArgError(f"argument --{exc.field.replace('_', '-')}: {exc}") from None
    recs = sweep(
        args.controller,
        ref,
        args.k_sw,
        args.alpha,
        phi,
        args.duration,
        mode=args.mode,
        plant=args.plant,
        load_kg=args.load_kg,
        load_at_s=args.load_at,
        seed=args.seed,
    )
    print(f"{'k_sw':>8} {'alpha':>7} {'phi':>8} {'rmse_deg':>9} {'max|e|':>8}  diverged")
    for r in recs[: args.top]:
        phi_s = "-" if r["phi"] is None else f"{r['phi']:.4g}"
        rm = "nan" if r["rmse_deg"] is None else f"{r['rmse_deg']:.3f}"
        mx = "nan" if r["max_abs_e_deg"] is None else f"{r['max_abs_e_deg']:.3f}"
        print(f"{r['k_sw']:>8.4g} {r['alpha']:>7.4g} {phi_s:>8} {rm:>9} {mx:>8}  {r['diverged']}")
    print(f"{len(recs)} runs, best first")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(recs, fh, indent=1)
    return 0


def _cmd_identify(args: argparse.Namespace) -> int:
    try:
        from . import identify
    except ImportError:  # pragma: no cover - arrives with the identification work
        raise ArgError("identify is not available in this build") from None
    result: int = identify.cli_main(args)
    return result


def build_parser() -> argparse.ArgumentParser:
    """The full parser, with plugin commands from the ``pam_control.commands`` entry points."""
    parser = _Parser(prog="pam-control", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    plants = ("arx", "twin", "twin-itv")
    p = sub.add_parser("simulate", help="one closed-loop run to a trace CSV")
    _add_common_run_args(p, plants)
    p.add_argument("--amplitude", type=bounded_float(0.0, 90.0), default=20.0, help="deg [0, 90]")
    p.add_argument("--duration", type=bounded_float(0.0, 3600.0, lo_open=True), default=30.0)
    p.add_argument("--k-sw", type=bounded_float(0.0, lo_open=True), default=None)
    p.add_argument("--alpha", type=bounded_float(0.0, 1.0, True, True), default=None)
    p.add_argument("--phi", type=bounded_float(0.0, lo_open=True), default=None)
    p.add_argument("--boundary-layer", type=bounded_float(0.0, lo_open=True), default=None)
    p.add_argument("--out", required=True, help="trace CSV path")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("table3", help="the paper's Table III grid beside the paper's numbers")
    p.add_argument("--plant", choices=plants, default="arx")
    p.add_argument("--mode", choices=("paper", "safe"), default="paper")
    p.add_argument(
        "--duration",
        type=bounded_float(0.0, 3600.0, lo_open=True),
        default=None,
        help="s per cell (default: 3 periods, at least 20 s)",
    )
    p.add_argument(
        "--boundary-layer",
        type=bounded_float(0.0, lo_open=True),
        default=None,
        help="boundary layer Phi, deg (safe mode only), added to Table II's gains",
    )
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=0)
    p.add_argument(
        "--split",
        action="store_true",
        help="also print each cell's error split: tracking part / the rest, equivalent lag",
    )
    p.add_argument("--json", default=None, help="write flat records to this JSON file")
    p.add_argument("--csv", default=None, help="write flat records to this CSV file")
    p.set_defaults(func=_cmd_table3)

    p = sub.add_parser(
        "trend",
        help="does the SMC error rise with frequency and load? Table III's pure-sine rows on "
        "variants of the twin, each identified",
    )
    p.add_argument("--mode", choices=("paper", "safe"), default="safe")
    p.add_argument(
        "--duration",
        type=bounded_float(0.0, 3600.0, lo_open=True),
        default=None,
        help="s per cell (default: 3 periods, at least 20 s)",
    )
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=0)
    p.add_argument("--json", default=None, help="write the records to this JSON file")
    p.set_defaults(func=_cmd_trend)

    p = sub.add_parser("sweep", help="a vectorised gain grid, best first")
    _add_common_run_args(p, plants)
    p.add_argument("--amplitude", type=bounded_float(0.0, 90.0), default=20.0)
    p.add_argument("--k-sw", type=grid, required=True, help="LO:HI:N")
    p.add_argument("--alpha", type=grid, required=True, help="LO:HI:N")
    p.add_argument("--phi", type=grid, default=None, help="LO:HI:N (ASMC)")
    p.add_argument("--duration", type=bounded_float(0.0, 3600.0, lo_open=True), required=True)
    p.add_argument("--top", type=bounded_int(1, 1_000_000), default=10, help="rows to print")
    p.add_argument("--json", default=None)
    p.set_defaults(func=_cmd_sweep)

    p = sub.add_parser("identify", help="least-squares ARX model from a plant or a trace CSV")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--plant", choices=plants, default=None, help="excite this plant")
    src.add_argument("--from", dest="from_csv", default=None, help="trace CSV to fit")
    src.add_argument("--run", type=bounded_int(1, 2**62), default=None, help="recorded run id")
    p.add_argument("--db", default=None, help="run database (with --run)")
    p.add_argument("--na", type=bounded_int(1, 8), default=2)
    p.add_argument("--nb", type=bounded_int(1, 8), default=2)
    p.add_argument("--excitation", choices=("prbs", "multisine"), default="prbs")
    p.add_argument("--duration", type=bounded_float(1.0, 3600.0), default=60.0, help="s")
    p.add_argument("--amplitude-v", type=bounded_float(0.0, 2.0, lo_open=True), default=0.3)
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=0)
    p.add_argument(
        "--method",
        choices=("oe", "ls"),
        default="oe",
        help="output-error (default; right for sensor noise) or equation-error least squares",
    )
    p.add_argument(
        "--holdout",
        type=bounded_float(0.0, 0.9),
        default=0.25,
        help="last fraction held out for the fit %% [0, 0.9]",
    )
    p.add_argument("--json", default=None)
    p.set_defaults(func=_cmd_identify)

    for ep in entry_points(group="pam_control.commands"):
        try:
            register = ep.load()
        except (ImportError, AttributeError) as exc:  # a plugin not (yet) available
            msg = f"unavailable: {exc}"
            q = sub.add_parser(ep.name, help=msg)
            q.set_defaults(func=lambda _a, m=msg: _fail(m))
            continue
        register(sub)
    return parser


def _fail(message: str) -> int:
    raise ArgError(message)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``pam-control``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status: int = args.func(args)
    except ArgError as exc:
        print(f"pam-control {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:
        print(f"pam-control {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    return status


if __name__ == "__main__":  # pragma: no cover
    # Run the installed module's main, so that handlers' ArgError is the class main() catches.
    from pam_control.cli import main as _main

    sys.exit(_main())
