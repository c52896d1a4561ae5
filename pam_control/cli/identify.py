"""``pam-control identify``: an ARX fit from an excited plant, a trace CSV or a recorded run."""

from __future__ import annotations

import argparse
import json

from .. import names
from .common import (
    ArgError,
    Command,
    Parser,
    add_noise_arg,
    bounded_float,
    bounded_int,
)

__all__ = ["COMMANDS"]


def _populate_identify(p: Parser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--plant", choices=names.PLANTS, default=None, help="excite this plant")
    src.add_argument("--from", dest="from_csv", default=None, help="trace CSV to fit")
    src.add_argument("--run", type=bounded_int(1, 2**62), default=None, help="recorded run id")
    p.add_argument("--db", default=None, help="run database (with --run)")
    p.add_argument("--na", type=bounded_int(1, 8), default=2)
    p.add_argument("--nb", type=bounded_int(1, 8), default=2)
    p.add_argument(
        "--excitation", choices=("prbs", "multisine"), default=None, help="with --plant (prbs)"
    )
    p.add_argument(
        "--duration", type=bounded_float(1.0, 3600.0), default=None, help="s, with --plant (60)"
    )
    p.add_argument(
        "--amplitude-v",
        type=bounded_float(0.0, 2.0, lo_open=True),
        default=None,
        help="V, with --plant (0.3)",
    )
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=None, help="with --plant (0)")
    add_noise_arg(p)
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


def _cmd_identify(args: argparse.Namespace) -> int:
    """``pam-control identify``: excite a plant, or read a trace CSV or a recorded run, and fit."""
    import numpy as np

    from ..identify import identify_plant, identify_trace
    from ..model import TABLE1_K_WN_ZETA
    from ..plants.registry import make_plant
    from ..runs.data import load_run_trace
    from ..simulate import Trace
    from ..studies import plant_noise_deg

    na, nb = int(args.na), int(args.nb)
    method = getattr(args, "method", "oe") or "oe"
    holdout = getattr(args, "holdout", 0.25)
    excitation_opts = {
        "excitation": "--excitation",
        "duration": "--duration",
        "amplitude_v": "--amplitude-v",
        "seed": "--seed",
        "plant_noise_deg": "--plant-noise-deg",
    }
    if args.plant is None:
        for name, opt in excitation_opts.items():
            if getattr(args, name) is not None:
                raise ArgError(f"argument {opt}: excites a plant (with --plant), not a recording")
    if args.db is not None and args.run is None:
        raise ArgError("argument --db: the run database of --run (give --run ID)")
    if args.plant is not None:
        args.excitation = args.excitation or "prbs"
        args.duration = 60.0 if args.duration is None else args.duration
        args.amplitude_v = 0.3 if args.amplitude_v is None else args.amplitude_v
        args.seed = 0 if args.seed is None else args.seed
        plant = make_plant(args.plant, seed=args.seed, noise_std_deg=args.plant_noise_deg)
        fit, _ = identify_plant(
            plant,
            args.excitation,
            args.duration,
            args.amplitude_v,
            args.seed,
            na,
            nb,
            holdout,
            method,
        )
        source = f"plant {args.plant}, {args.excitation} ±{args.amplitude_v:g} V, "
        source += f"{args.duration:g} s, seed {args.seed}"
        fit.extra["plant_noise_deg"] = plant_noise_deg(plant)
    else:
        if args.from_csv is not None:
            trace = Trace.from_csv(args.from_csv)
            source = f"trace {args.from_csv}"
        elif args.run is not None:
            trace = load_run_trace(args.db, args.run)
            source = f"run {args.run}"
        else:  # pragma: no cover - argparse requires one source
            raise ArgError("one of --plant, --from, --run is required")
        ok = np.isfinite(trace["u"]) & np.isfinite(trace["theta"])
        if not np.all(ok):
            raise ArgError("the trace has rows without u or theta; identify needs every row")
        try:
            fit = identify_trace(trace, na, nb, holdout, method)
        except ValueError as exc:
            raise ArgError(str(exc)) from None
        fit.extra["source"] = source
    print(f"identify: {source}")
    print(fit.format())
    if fit.K is not None and fit.wn is not None and fit.zeta is not None:
        K1, wn1, z1 = TABLE1_K_WN_ZETA
        print(
            f"  Table I (a2 = +0.9576): K = {K1:g} deg/V, wn = {wn1:g} rad/s, zeta = {z1:g}; "
            f"ours / Table I: {fit.K / K1:.3f}, {fit.wn / wn1:.3f}, {fit.zeta / z1:.3f}"
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(fit.to_dict(), fh, indent=1)
    return 0


#: The sub-commands of this module: name, one-line help, the function that adds the options.
COMMANDS: dict[str, Command] = {
    "identify": Command(
        "least-squares ARX model from a plant or a trace CSV",
        _populate_identify,
    ),
}
