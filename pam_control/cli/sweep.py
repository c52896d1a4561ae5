"""``pam-control sweep``: a gain grid over any controller's fields, best first."""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from .. import names
from .common import (
    ArgError,
    Command,
    Parser,
    add_common_run_args,
    add_controller_args,
    base_controller,
    bounded_float,
    bounded_int,
    check_load_at,
    dask_address,
    refuse_inactive,
    write_json,
)

__all__ = ["COMMANDS"]


def _populate_sweep(p: Parser) -> None:
    from ..studies import SWEEP_COSTS, SWEEP_W_DU_DEG_PER_V, SWEEP_W_SAT_DEG

    add_common_run_args(p, names.PLANTS)
    p.add_argument("--amplitude", type=bounded_float(0.0, 90.0), default=20.0)
    add_controller_args(p, grids=True)
    p.add_argument("--duration", type=bounded_float(0.0, 3600.0, lo_open=True), required=True)
    p.add_argument("--top", type=bounded_int(1, 1_000_000), default=10, help="rows to print")
    p.add_argument(
        "--cost",
        choices=SWEEP_COSTS,
        default="rmse",
        help="what the ranking minimises: rmse (deg), or rmse+effort = RMSE + w_sat x saturated "
        "fraction + w_du x mean |du| per tick",
    )
    p.add_argument(
        "--w-sat-deg",
        type=bounded_float(0.0, 1000.0),
        default=None,
        help=f"rmse+effort: deg per saturated fraction [0, 1000] (default {SWEEP_W_SAT_DEG:g})",
    )
    p.add_argument(
        "--w-du-deg-per-v",
        type=bounded_float(0.0, 1000.0),
        default=None,
        help=f"rmse+effort: deg per V of mean |du| per tick [0, 1000] "
        f"(default {SWEEP_W_DU_DEG_PER_V:g})",
    )
    p.add_argument(
        "--dask",
        type=dask_address,
        default=None,
        help="run the grid on Dask: local (a LocalCluster), or tcp://HOST:PORT of a scheduler",
    )
    p.add_argument(
        "--workers", type=bounded_int(1, 256), default=2, help="with --dask local [1, 256]"
    )
    p.add_argument("--json", default=None)
    p.set_defaults(func=_cmd_sweep)


def _cmd_sweep(args: argparse.Namespace) -> int:
    import contextlib

    from ..controllers import GainError, all_params, patch_config, spec
    from ..metrics import steady_state_start_s
    from ..plants.registry import default_noise_deg
    from ..references import Reference, ReferenceError
    from ..studies import SWEEP_W_DU_DEG_PER_V, SWEEP_W_SAT_DEG, sweep, sweep_edges

    check_load_at(args)
    if args.cost == "rmse" and (args.w_sat_deg is not None or args.w_du_deg_per_v is not None):
        opt = "--w-sat-deg" if args.w_sat_deg is not None else "--w-du-deg-per-v"
        raise ArgError(f"argument {opt}: a weight of the rmse+effort cost (add --cost rmse+effort)")
    w_sat = SWEEP_W_SAT_DEG if args.w_sat_deg is None else args.w_sat_deg
    w_du = SWEEP_W_DU_DEG_PER_V if args.w_du_deg_per_v is None else args.w_du_deg_per_v
    try:
        ref = Reference(args.reference, args.amplitude, args.freq)
    except ReferenceError as exc:
        raise ArgError(f"argument --{exc.field.replace('_', '-')}: {exc}") from None
    base = base_controller(args)
    axes: dict[str, list[float]] = {}
    fixed: dict[str, Any] = {}
    for name in all_params():
        v = getattr(args, name, None)
        if v is None:
            continue
        if isinstance(v, list) and len(v) > 1:
            axes[name] = v
        elif isinstance(v, list):
            fixed[name] = v[0]
        else:
            fixed[name] = v
    given = set(axes) | set(fixed)
    if base.kind in ("asmc", "smc") and args.preset is None and "mode" not in fixed:
        fixed["mode"] = "paper"
    try:
        base = patch_config(base, fixed)
        for name, vals in axes.items():  # every grid value in bounds before anything runs
            for v in vals:
                refuse_inactive(patch_config(base, {name: v}), given - {name} | {name})
    except GainError as exc:
        raise ArgError(f"argument --{exc.field.replace('_', '-')}: {exc}") from None
    refuse_inactive(base, set(fixed) & given)
    if not axes:
        raise ArgError("give at least one field as a grid LO:HI:N (e.g. --k-sw 0.1:1:10)")
    noise = default_noise_deg(args.plant) if args.plant_noise_deg is None else args.plant_noise_deg
    with contextlib.ExitStack() as stack:
        ex: Any = None
        chunk: int | None = None
        if args.dask is not None:
            from ..executors import DaskExecutor

            ex = stack.enter_context(DaskExecutor(args.dask, args.workers))
            print(f"dask: scheduler {ex.address}, {ex.n_workers} workers", file=sys.stderr)
            n = math.prod(len(v) for v in axes.values())
            # Batched kinds: one vectorised chunk per worker; the others: one run per task.
            batched = args.plant == "arx" and spec(base.kind).batched
            chunk = -(-n // ex.n_workers) if batched else 1
        recs = sweep(
            base.kind,
            ref,
            duration_s=args.duration,
            plant=args.plant,
            load_kg=args.load_kg,
            load_at_s=args.load_at,
            noise_std_deg=noise,
            seed=args.seed,
            base=base,
            grid=axes,
            cost=args.cost,
            w_sat_deg=w_sat,
            w_du_deg_per_v=w_du,
            executor=ex,
            chunk_size=chunk,
        )
    names = list(axes)
    print(
        "".join(f"{n:>10}" for n in names)
        + f" {'rmse_deg':>9} {'max|e|':>8} {'sat %':>6} {'|du| V':>7} {'cost':>7}  diverged"
    )

    def num(v: float | None, f: str) -> str:
        return "nan" if v is None else format(v, f)

    for r in recs[: args.top]:
        row = "".join(f"{r[n]:>10.4g}" for n in names)
        sat = None if r["saturated_fraction"] is None else 100 * r["saturated_fraction"]
        print(
            f"{row} {num(r['rmse_deg'], '.3f'):>9} {num(r['max_abs_e_deg'], '.3f'):>8} "
            f"{num(sat, '.1f'):>6} {num(r['chattering_v'], '.4f'):>7} "
            f"{num(r['cost'], '.3f'):>7}  {r['diverged']}"
        )
    how = "vectorised" if recs and recs[0]["batched"] else "one by one (not batched)"
    mode = getattr(base, "mode", None)
    cost = (
        args.cost
        if args.cost == "rmse"
        else f"{args.cost} (w_sat {w_sat:g} deg, w_du {w_du:g} deg/V)"
    )
    print(
        f"{len(recs)} runs of {base.kind}{'' if mode is None else ' (' + mode + ' mode)'} on "
        f"{args.plant} (noise {noise:g} deg), {how}, ranked by {cost}, best first"
    )
    edges = sweep_edges(recs, axes)
    for name in edges:
        vals = axes[name]
        side = "LO" if recs[0][name] == min(vals) else "HI"
        print(
            f"warning: the best {name} = {recs[0][name]:g} is on the grid's edge ({side}); "
            "the optimum may lie outside it: widen the grid",
            file=sys.stderr,
        )
    if args.json:
        write_json(
            args.json,
            {
                "command": "sweep",
                "kind": base.kind,
                "mode": mode,
                "preset": args.preset,
                "plant": args.plant,
                "plant_noise_deg": noise,
                "reference": ref.to_dict(),
                "duration_s": args.duration,
                "window_start_s": steady_state_start_s(args.duration, ref.period_s),
                "load_kg": args.load_kg,
                "load_at_s": args.load_at,
                "seed": args.seed,
                "cost": args.cost,
                "w_sat_deg": w_sat if args.cost != "rmse" else None,
                "w_du_deg_per_v": w_du if args.cost != "rmse" else None,
                "base": base.to_dict(),
                "grid": axes,
                "batched": bool(recs and recs[0]["batched"]),
                "best_on_edge": edges,
                "executor": "in-process" if args.dask is None else ex.address,
                "runs": recs,
            },
        )
    return 0


#: The sub-commands of this module: name, one-line help, the function that adds the options.
COMMANDS: dict[str, Command] = {
    "sweep": Command(
        "a gain grid over any controller's fields, best first",
        _populate_sweep,
    ),
}
