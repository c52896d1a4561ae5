"""The ``pam-control`` command.

Offline commands live here (``simulate``, ``table3``, ``trend``, ``sweep``, ``robustness``,
``ablation``, ``identify``).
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
from collections.abc import Callable, Iterable, Sequence
from importlib.metadata import entry_points
from typing import Any, NoReturn

__all__ = ["ArgError", "bounded_float", "bounded_int", "build_parser", "main", "refuse_inactive"]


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


def _kinds() -> tuple[str, ...]:
    from .controllers import kind_names

    return kind_names()


def _presets() -> tuple[str, ...]:
    from .controllers import PRESETS

    return tuple(PRESETS)


_PRESET_HELP = (
    "a named controller: a built-in preset ({}) or a user preset of the presets file "
    "(--presets-file)"
)


def _add_preset_args(p: argparse.ArgumentParser, help_text: str | None = None) -> None:
    """``--preset NAME`` (built-in, then the user presets file) and ``--presets-file PATH``."""
    p.add_argument(
        "--preset",
        metavar="NAME",
        default=None,
        help=help_text or _PRESET_HELP.format(", ".join(_presets())),
    )
    p.add_argument(
        "--presets-file",
        metavar="PATH",
        default=None,
        help="the user presets file (default: the server's, beside the run database: "
        "$PAM_DB's or the default database's <name>.presets.json)",
    )


def preset_from_args(args: argparse.Namespace) -> Any:
    """The settings of ``--preset``: a built-in preset, else a user preset of the presets file.

    The file is ``--presets-file``, else the one the server uses with the same environment
    (:func:`pam_control.userpresets.default_presets_path`). A given ``--presets-file`` must
    exist; the default one may be absent (no user presets).

    Raises
    ------
    ArgError
        An unknown name (the message lists every preset there is), a user preset that no longer
        validates, or a ``--presets-file`` that does not exist.
    OSError
        The presets file exists but is not one (exit status 1, as for any file error).
    """
    from pathlib import Path

    from .controllers import GainError
    from .userpresets import PresetsFileError, default_presets_path, resolve_preset

    path = args.presets_file
    if path is not None and not Path(path).is_file():
        raise ArgError(f"argument --presets-file: no presets file at {path}")
    if path is None:
        path = default_presets_path()
    try:
        cfg, _source = resolve_preset(args.preset, path)
    except GainError as exc:
        raise ArgError(f"argument --preset: {exc}") from None
    except PresetsFileError as exc:
        raise OSError(str(exc)) from None
    return cfg


class _Null:
    """``none`` on the command line: set a nullable field to null (off / derived)."""

    def __repr__(self) -> str:
        return "none"


NULL = _Null()


def _field_value(text: str) -> float | _Null:
    """A controller field's value on the command line: a number, or ``none``/``null``."""
    if text.lower() in ("none", "null"):
        return NULL
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number (or none)") from None


def _add_controller_args(p: argparse.ArgumentParser, grids: bool = False) -> None:
    """``--controller``, ``--preset`` and one option per controller field, from the registry.

    The options are generated from the kinds' :class:`~pam_control.controllers.Param` records
    (``--k-sw``, ``--lam``, ``--slew-v-per-s`` ...); a field that is not the chosen kind's is
    refused with a message, and bounds are checked by the settings themselves.
    """
    from .controllers import all_params

    p.add_argument(
        "--controller",
        choices=_kinds(),
        default=None,
        help="controller kind (default asmc, or the preset's)",
    )
    _add_preset_args(p)
    for prm in all_params().values():
        opt = "--" + prm.name.replace("_", "-")
        unit = f" ({prm.unit})" if prm.unit else ""
        if prm.type == "choice":
            p.add_argument(opt, choices=prm.choices, default=None, help=prm.doc)
        elif grids:
            p.add_argument(
                opt, type=grid, default=None, help=f"{prm.doc}{unit}: LO:HI:N or one value"
            )
        else:
            p.add_argument(opt, type=_field_value, default=None, help=f"{prm.doc}{unit}")


def controller_from_args(args: argparse.Namespace) -> Any:
    """The controller settings the options ask for (``--preset``, ``--controller``, fields).

    Raises
    ------
    ArgError
        Naming the option and its bounds, for a value out of bounds, a field the kind does not
        have, or ``--controller`` contradicting ``--preset``.
    """
    from .controllers import GainError, all_params, patch_config, spec

    try:
        if args.preset is not None:
            base = preset_from_args(args)
            if args.controller is not None and args.controller != base.kind:
                raise ArgError(
                    f"argument --controller: preset {args.preset!r} is a {base.kind!r} controller"
                )
        else:
            kind = args.controller or "asmc"
            base = spec(kind).default_config()
        changes: dict[str, Any] = {}
        for name in all_params():
            v = getattr(args, name, None)
            if v is not None:
                changes[name] = None if v is NULL else v
        given = {n for n, v in changes.items() if v is not None}
        if base.kind in ("asmc", "smc") and "mode" not in changes and args.preset is None:
            changes["mode"] = "paper"
        cfg = patch_config(base, changes)
    except GainError as exc:
        raise ArgError(f"argument --{exc.field.replace('_', '-')}: {exc}") from None
    refuse_inactive(cfg, given)
    return cfg


def refuse_inactive(cfg: Any, given: Iterable[str]) -> None:
    """Refuse a controller field given on the command line that ``cfg`` would not use.

    Raises
    ------
    ArgError
        ``argument --FIELD: <why it would be ignored>`` for the first such field (in the kind's
        field order), e.g. ``--boundary-layer`` in the paper's mode.
    """
    inactive = cfg.inactive_fields()
    given = set(given)
    for name in cfg.field_names():
        if name in given and name in inactive:
            raise ArgError(
                f"argument --{name.replace('_', '-')}: {inactive[name]}; a {cfg.kind} "
                "controller here would ignore it"
            )


def _add_noise_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--plant-noise-deg",
        type=bounded_float(0.0, 10.0),
        default=None,
        help="potentiometer noise of the simulated plant, deg (1 sigma) [0, 10] (default: the "
        "plant's own, 0.05 for every plant)",
    )


def _check_load_at(args: argparse.Namespace) -> None:
    if args.load_at is not None and args.load_kg == 0.0:
        raise ArgError("argument --load-at: a load step needs --load-kg > 0 (the load is 0 kg)")


def _add_common_run_args(p: argparse.ArgumentParser, plants: Sequence[str]) -> None:
    p.add_argument("--plant", choices=plants, default="arx", help="simulated rig (default arx)")
    p.add_argument("--reference", choices=_REF_KINDS, default="pure-sine")
    p.add_argument("--freq", type=_FREQ, default=0.1, help="reference frequency, Hz [0.01, 5]")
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
    _add_noise_arg(p)


def _cmd_simulate(args: argparse.Namespace) -> int:
    if getattr(args, "from_run", None) is not None:
        return _cmd_simulate_from_run(args)
    from .controllers import make_controller
    from .experiments import make_plant, plant_noise_deg
    from .references import Reference, ReferenceError
    from .simulate import simulate

    cfg = controller_from_args(args)
    _check_load_at(args)
    try:
        ref = Reference(args.reference, args.amplitude, args.freq)
    except ReferenceError as exc:
        raise ArgError(f"argument --{exc.field.replace('_', '-')}: {exc}") from None
    if ref.peak_deg > 90.0:
        raise ArgError(f"argument --amplitude: peak {ref.peak_deg:g} deg exceeds 90 deg")
    at_start = args.load_at is None
    plant = make_plant(
        args.plant,
        load_kg=args.load_kg if at_start else 0.0,
        seed=args.seed,
        noise_std_deg=args.plant_noise_deg,
    )
    events = [] if at_start else [(args.load_at, args.load_kg)]
    tr = simulate(plant, make_controller(cfg), ref, args.duration, events)
    tr.to_csv(args.out)
    m = tr.metrics(min(ref.period_s, args.duration / 2), float(cfg.u_max))
    print(
        f"wrote {len(tr)} ticks to {args.out}; plant {plant.name} "
        f"(noise {plant_noise_deg(plant):g} deg); {cfg.kind}"
        f"{' (' + args.preset + ')' if args.preset else ''}: steady-state RMSE "
        f"{m['rmse_deg']:.3f} deg, max|e| {m['max_abs_e_deg']:.3f} deg (t >= "
        f"{m['window_start_s']:g} s); saturated {100 * m['saturated_fraction']:.1f} %, mean |du| "
        f"{m['chattering_v']:.4f} V/tick, {m['du_sign_flips_per_s']:.1f} reversals/s"
    )
    return 0


def _cmd_table3(args: argparse.Namespace) -> int:
    from .experiments import format_error_split, format_preset_table3, format_table3, run_table3

    if args.preset is not None:
        if args.mode is not None or args.boundary_layer is not None:
            raise ArgError("argument --preset: give either a preset or --mode/--boundary-layer")
        recs = run_table3(
            plant=args.plant,
            duration_s=args.duration,
            seed=args.seed,
            controller=preset_from_args(args),
            preset=args.preset,
            noise_std_deg=args.plant_noise_deg,
        )
        print(format_preset_table3(recs))
    else:
        mode = args.mode or "paper"
        if args.boundary_layer is not None and mode != "safe":
            raise ArgError("argument --boundary-layer: acts in safe mode only (add --mode safe)")
        recs = run_table3(
            plant=args.plant,
            mode=mode,
            duration_s=args.duration,
            seed=args.seed,
            boundary_layer=args.boundary_layer,
            noise_std_deg=args.plant_noise_deg,
        )
        print(format_table3(recs))
    if args.split:
        print()
        print(format_error_split(recs))
    _write_json(args.json, recs)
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
    _write_json(args.json, recs)
    return 0


def _write_json(path: str | None, records: Any) -> None:
    """Write ``records`` as indented JSON to ``path`` (nothing when None)."""
    if path:
        with open(path, "w") as fh:
            json.dump(records, fh, indent=1, default=_json_default)


def _json_default(o: Any) -> Any:
    if hasattr(o, "item"):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _cmd_sweep(args: argparse.Namespace) -> int:
    import contextlib

    from .controllers import GainError, all_params, patch_config, spec
    from .experiments import SWEEP_W_DU_DEG_PER_V, SWEEP_W_SAT_DEG, sweep, sweep_edges
    from .metrics import steady_state_start_s
    from .plants.registry import default_noise_deg
    from .references import Reference, ReferenceError

    _check_load_at(args)
    if args.cost == "rmse" and (args.w_sat_deg is not None or args.w_du_deg_per_v is not None):
        opt = "--w-sat-deg" if args.w_sat_deg is not None else "--w-du-deg-per-v"
        raise ArgError(f"argument {opt}: a weight of the rmse+effort cost (add --cost rmse+effort)")
    w_sat = SWEEP_W_SAT_DEG if args.w_sat_deg is None else args.w_sat_deg
    w_du = SWEEP_W_DU_DEG_PER_V if args.w_du_deg_per_v is None else args.w_du_deg_per_v
    try:
        ref = Reference(args.reference, args.amplitude, args.freq)
    except ReferenceError as exc:
        raise ArgError(f"argument --{exc.field.replace('_', '-')}: {exc}") from None
    if args.preset is not None:
        base = preset_from_args(args)
        if args.controller is not None and args.controller != base.kind:
            raise ArgError(
                f"argument --controller: preset {args.preset!r} is a {base.kind!r} controller"
            )
    else:
        base = spec(args.controller or "asmc").default_config()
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
            from .executors import DaskExecutor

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
        _write_json(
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


def _cmd_robustness(args: argparse.Namespace) -> int:
    from .experiments import format_robustness, robustness_study

    cfg = controller_from_args(args)
    recs = robustness_study(
        cfg, duration_s=args.duration, seed=args.seed, noise_std_deg=args.plant_noise_deg
    )
    nz = "the twin's own" if args.plant_noise_deg is None else f"{args.plant_noise_deg:g} deg"
    print(f"controller {cfg.kind}{' (' + args.preset + ')' if args.preset else ''}, design "
          f"model Table I, on variants of the twin (noise {nz} where the variant does not "
          "set it)")  # fmt: skip
    print(format_robustness(recs))
    _write_json(args.json, recs)
    return 0


def _cmd_ablation(args: argparse.Namespace) -> int:
    from .experiments import ablation_study, format_ablation

    recs = ablation_study(seed=args.seed)
    print(format_ablation(recs))
    _write_json(args.json, recs)
    return 0


def _cmd_experiment(args: argparse.Namespace) -> int:
    """``pam-control experiment FILE``: offline with ``--plant``, else on the live server."""
    from pathlib import Path

    from .scenario import Experiment, ExperimentError
    from .userpresets import PresetsFileError, default_presets_path

    presets_file = args.presets_file
    if presets_file is not None and args.plant is None:
        raise ArgError("argument --presets-file: offline only (with --plant)")
    if presets_file is not None and not Path(presets_file).is_file():
        raise ArgError(f"argument --presets-file: no presets file at {presets_file}")
    if args.plant is not None and presets_file is None:
        presets_file = default_presets_path()  # offline: the server's user presets too
    try:
        exp = Experiment.from_file(args.file, presets_file=presets_file)
    except PresetsFileError as exc:
        raise OSError(str(exc)) from None
    except ExperimentError as exc:
        if exc.field == "file":
            raise OSError(str(exc)) from None
        raise ArgError(f"{args.file}: {exc}") from None
    if args.plant is None:
        return _experiment_live(args, exp)
    return _experiment_offline(args, exp)


def _print_events(events: list[dict[str, Any]], Ts: float) -> None:
    for ev in events:
        skip = ("k", "t", "kind", "k_abs", "applied_k", "value")
        what = {**ev.get("value", {}), **{k: v for k, v in ev.items() if k not in skip}}
        print(f"  k={ev['k']:>7}  t={ev['k'] * Ts:9.3f} s  {ev['kind']} {what if what else ''}")


def _experiment_offline(args: argparse.Namespace, exp: Any) -> int:
    from .experiments import make_plant
    from .scenario import run_offline

    plant = make_plant(args.plant, seed=args.seed)
    tr, events = run_offline(exp, plant)
    name = exp.preset or exp.controller.kind
    print(f"experiment {args.file}: {exp.n_ticks} ticks on {plant.name}, controller {name}")
    _print_events(events, exp.Ts)
    m = tr.metrics(0.0, 2.0)
    print(
        f"RMSE {m['rmse_deg']:.3f} deg, max|e| {m['max_abs_e_deg']:.3f} deg, saturated "
        f"{100 * m['saturated_fraction']:.1f} %, mean |du| {m['chattering_v']:.4f} V/tick"
    )
    if args.out:
        tr.to_csv(args.out)
        print(f"wrote {len(tr)} ticks to {args.out}")
    _write_json(args.json, {"experiment": exp.to_dict(), "events": events, "metrics": m})
    return 0


def _http_json(
    method: str, url: str, token: str | None, body: Any = None, timeout_s: float = 10.0
) -> tuple[int, Any]:
    """One request to the server; ``(status, parsed JSON body or text)``."""
    import json
    import urllib.error
    import urllib.request

    data = None if body is None else json.dumps(body, default=str).encode()
    req = urllib.request.Request(url, data=data, method=method)
    req.add_header("Content-Type", "application/json")
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as resp:
            status, raw = int(resp.status), resp.read()
    except urllib.error.HTTPError as exc:
        status, raw = int(exc.code), exc.read()
    except (urllib.error.URLError, TimeoutError, ConnectionError) as exc:
        reason = getattr(exc, "reason", exc)
        raise OSError(f"cannot reach the server at {url}: {reason}") from None
    try:
        return status, json.loads(raw)
    except ValueError:
        return status, raw.decode(errors="replace")


def _experiment_live(args: argparse.Namespace, exp: Any) -> int:
    """POST the file's body to ``/api/experiments``, follow it to its end, print its ticks."""
    import time

    base = args.server.rstrip("/")
    status, rep = _http_json("POST", f"{base}/api/experiments", args.token, exp.source)
    if status != 200:
        msg = rep.get("message", rep) if isinstance(rep, dict) else rep
        if status == 422:
            raise ArgError(f"{args.file}: the server refused it: {msg}")
        raise OSError(f"the server refused the experiment ({status}): {msg}")
    run_id, k0 = rep["run_id"], rep["k_start"]
    print(f"experiment {args.file}: {rep['n_ticks']} ticks on {base}, run {run_id} from k={k0}")
    cur = rep
    deadline = time.monotonic() + exp.duration_s + 30.0
    while cur.get("state") == "running" or cur.get("db_run_id") is None:
        if time.monotonic() > deadline:
            raise OSError(f"the experiment did not end within {exp.duration_s + 30.0:g} s")
        time.sleep(min(0.25, max(0.05, exp.duration_s / 20)))
        status, got = _http_json("GET", f"{base}/api/experiments/current", args.token)
        if status != 200 or not isinstance(got, dict):
            raise OSError(f"GET /api/experiments/current answered {status}: {got}")
        cur = got.get("experiment") or {}
        if cur.get("run_id") != run_id:
            raise OSError(f"another experiment replaced run {run_id}")
        if cur.get("state") != "running" and not args.out and not args.json:
            break  # the database id is only needed to fetch the run
    # each as applied: its run tick is the one the loop applied it at
    events = [{**e, "k": e["applied_k"]} for e in cur["events"] if e["applied_k"] is not None]
    _print_events(events, exp.Ts)
    ended = cur.get("ended")
    print(f"ended: {ended} ({cur.get('reason')}), db run {cur.get('db_run_id')}")
    if args.out and cur.get("db_run_id") is not None:
        import urllib.request

        url = f"{base}/api/runs/{cur['db_run_id']}/samples.csv"
        req = urllib.request.Request(url)
        if args.token:
            req.add_header("Authorization", f"Bearer {args.token}")
        with urllib.request.urlopen(req, timeout=60) as resp, open(args.out, "wb") as fh:
            fh.write(resp.read())
        print(f"wrote the run to {args.out}")
    _write_json(args.json, {"experiment": exp.to_dict(), "live": cur})
    return 0 if ended == "done" else 1


def _cmd_identify(args: argparse.Namespace) -> int:
    """``pam-control identify``: excite a plant, or read a trace CSV or a recorded run, and fit."""
    import numpy as np

    from .experiments import plant_noise_deg
    from .identify import identify_plant, identify_trace
    from .model import TABLE1_K_WN_ZETA
    from .plants.registry import make_plant
    from .rundata import load_run_trace
    from .simulate import Trace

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


def _add_from_run_args(p: argparse.ArgumentParser) -> None:
    """``simulate --from-run ID [--db PATH]``: replay a recorded run (:mod:`.replay`)."""
    p.add_argument(
        "--from-run",
        metavar="ID",
        type=bounded_int(1, 2**62),
        default=None,
        help="replay recorded run ID on --plant (its controller, reference, load and events); "
        "the reference, controller and load options are then ignored",
    )
    p.add_argument(
        "--db",
        default=None,
        help="run database for --from-run (default: $PAM_DB, else "
        "$XDG_DATA_HOME/pam-control/runs.db)",
    )


def _cmd_simulate_from_run(args: argparse.Namespace) -> int:
    """Replay ``--from-run``: a trace CSV (JSON for a ``.json`` path), RMSE vs the run."""
    import json

    from .replay import ReplayError, replay_run
    from .rundata import RunNotFoundError

    try:
        res = replay_run(args.db, args.from_run, plant=args.plant, seed=args.seed)
    except FileNotFoundError as exc:
        raise ArgError(f"argument --db: {exc}") from None
    except RunNotFoundError as exc:
        raise ArgError(f"argument --from-run: {exc}") from None
    except ReplayError as exc:
        raise ArgError(f"argument --from-run: {exc}") from None
    if str(args.out).lower().endswith(".json"):
        with open(args.out, "w") as fh:
            json.dump(res.to_dict(), fh)
    else:
        res.trace.to_csv(args.out)
    c = res.comparison

    def f(v: float | None) -> str:
        return "-" if v is None else f"{v:.3f}"

    print(
        f"replayed run {args.from_run} ({c['ticks']} ticks, {len(res.applied)} events) on "
        f"{args.plant} to {args.out}: theta RMSE vs the recorded run {f(c['theta_rmse_deg'])} deg "
        f"(max {f(c['theta_max_abs_deg'])} deg), u {f(c['u_rmse_v'])} V; tracking RMSE "
        f"{f(c['rmse_deg'])} deg (recorded {f(c['recorded_rmse_deg'])} deg)"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The full parser, with plugin commands from the ``pam_control.commands`` entry points."""
    parser = _Parser(prog="pam-control", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    from .plants.registry import PLANTS

    plants = PLANTS
    p = sub.add_parser("simulate", help="one closed-loop run to a trace CSV")
    _add_common_run_args(p, plants)
    p.add_argument("--amplitude", type=bounded_float(0.0, 90.0), default=20.0, help="deg [0, 90]")
    p.add_argument("--duration", type=bounded_float(0.0, 3600.0, lo_open=True), default=30.0)
    _add_controller_args(p)
    p.add_argument("--out", required=True, help="trace CSV path")
    _add_from_run_args(p)
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("table3", help="the paper's Table III grid beside the paper's numbers")
    p.add_argument("--plant", choices=plants, default="arx")
    p.add_argument(
        "--mode", choices=("paper", "safe"), default=None, help="Table II's gains in this mode"
    )
    _add_preset_args(
        p,
        "run this named controller on the 12 signal x load cells instead: a built-in preset "
        f"({', '.join(_presets())}) or a user preset of the presets file",
    )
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
    _add_noise_arg(p)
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

    from .experiments import SWEEP_COSTS, SWEEP_W_DU_DEG_PER_V, SWEEP_W_SAT_DEG

    p = sub.add_parser("sweep", help="a gain grid over any controller's fields, best first")
    _add_common_run_args(p, plants)
    p.add_argument("--amplitude", type=bounded_float(0.0, 90.0), default=20.0)
    _add_controller_args(p, grids=True)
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
        type=_dask_address,
        default=None,
        help="run the grid on Dask: local (a LocalCluster), or tcp://HOST:PORT of a scheduler",
    )
    p.add_argument(
        "--workers", type=bounded_int(1, 256), default=2, help="with --dask local [1, 256]"
    )
    p.add_argument("--json", default=None)
    p.set_defaults(func=_cmd_sweep)

    p = sub.add_parser(
        "robustness",
        help="one controller, design model unchanged, on twins with noise, dead time, gain, load",
    )
    _add_controller_args(p)
    p.add_argument(
        "--duration", type=bounded_float(0.0, 3600.0, lo_open=True), default=None, help="s/cell"
    )
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=0)
    _add_noise_arg(p)
    p.add_argument("--json", default=None)
    p.set_defaults(func=_cmd_robustness)

    p = sub.add_parser("ablation", help="the hardware ASMC with one part removed at a time")
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=0)
    p.add_argument("--json", default=None)
    p.set_defaults(func=_cmd_ablation)

    p = sub.add_parser(
        "experiment", help="a declarative experiment file (TOML or JSON), live or offline"
    )
    p.add_argument("file", help="the experiment file (.toml, or .json)")
    p.add_argument(
        "--plant", choices=plants, default=None, help="run offline on this plant (else: live)"
    )
    p.add_argument(
        "--server",
        default="http://127.0.0.1:8000",
        help="the live server's URL (default http://127.0.0.1:8000)",
    )
    p.add_argument("--token", default=None, help="the live server's token")
    p.add_argument(
        "--presets-file",
        metavar="PATH",
        default=None,
        help="offline: the user presets file a {preset = NAME} controller may name (default: "
        "the server's, beside $PAM_DB's or the default database)",
    )
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=0)
    p.add_argument("--out", default=None, help="trace CSV path (live: the recorded run's)")
    p.add_argument("--json", default=None, help="events as applied (and metrics offline)")
    p.set_defaults(func=_cmd_experiment)

    p = sub.add_parser("identify", help="least-squares ARX model from a plant or a trace CSV")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--plant", choices=plants, default=None, help="excite this plant")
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
    _add_noise_arg(p)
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

    _add_tune(sub)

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


# -- tune (pam_control.tune) --------------------------------------------------------------------


def _dask_address(text: str) -> str:
    """``--dask``: ``local`` or ``tcp://HOST:PORT``."""
    host, _, port = text.removeprefix("tcp://").rpartition(":")
    if text == "local" or (text.startswith("tcp://") and host and port.isdigit()):
        return text
    raise argparse.ArgumentTypeError(f"{text!r} is not 'local' or tcp://HOST:PORT")


def _cells(text: str) -> tuple[tuple[str, float], ...]:
    from .tune import parse_cells

    try:
        return parse_cells(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _add_tune(sub: Any) -> None:
    from .tune import DEFAULT_BUDGET, DEFAULT_VARIANTS, TUNE_PLANTS, TUNE_SPACE

    p = sub.add_parser(
        "tune",
        help="gains of one controller kind for the worst of seeded plant variants (Table III cost)",
    )
    p.add_argument("--plant", choices=tuple(TUNE_PLANTS), default="twin-itv")
    _add_preset_args(
        p, "start from it (default hardware): a built-in preset or a user preset of the file"
    )
    p.add_argument(
        "--kind", choices=tuple(TUNE_SPACE), default=None, help="the kind (default the preset's)"
    )
    p.add_argument("--seed", type=bounded_int(0, 2**32 - 1), default=1, help="variants and DE")
    p.add_argument(
        "--budget",
        type=bounded_int(1, 100_000),
        default=DEFAULT_BUDGET,
        help=f"candidates scored at most [1, 100000] (default {DEFAULT_BUDGET})",
    )
    p.add_argument(
        "--quantile",
        type=bounded_float(0.0, 1.0, lo_open=True),
        default=1.0,
        help="of the variants' scores (0, 1] (default 1: the worst)",
    )
    p.add_argument(
        "--cells",
        type=_cells,
        default=None,
        help="Table III rows, e.g. pure:0.8,mixed:0.4 (default all six)",
    )
    p.add_argument(
        "--variants",
        type=bounded_int(0, 1000),
        default=DEFAULT_VARIANTS,
        help=f"drawn variants beside the nominal 0 and 5 kg [0, 1000] (default {DEFAULT_VARIANTS})",
    )
    p.add_argument("--fields", default=None, help="comma list of the kind's tuned fields")
    p.add_argument("--method", choices=("nelder-mead", "de"), default="nelder-mead")
    p.add_argument(
        "--w-sat", type=bounded_float(0.0, 1000.0), default=None, help="per saturated fraction"
    )
    p.add_argument("--w-du", type=bounded_float(0.0, 1000.0), default=None, help="per V/tick")
    p.add_argument(
        "--duration",
        type=bounded_float(0.0, 3600.0, lo_open=True),
        default=None,
        help="s per cell (default Table III's: 3 periods, at least 20 s)",
    )
    p.add_argument(
        "--dask", type=_dask_address, default=None, help="local, or tcp://HOST:PORT of a scheduler"
    )
    p.add_argument(
        "--workers", type=bounded_int(1, 256), default=2, help="with --dask local [1, 256]"
    )
    m = p.add_mutually_exclusive_group()
    m.add_argument(
        "--model-run",
        type=bounded_int(1, 2**62),
        default=None,
        help="design model: the ARX fit of this identification run (default Table I)",
    )
    m.add_argument(
        "--model-json",
        default=None,
        help="design model: a JSON file with a and b (identify --json's output)",
    )
    p.add_argument("--db", default=None, help="run database (with --model-run)")
    p.add_argument("--no-table3", action="store_true", help="skip Table III of both at the end")
    p.add_argument("--json", default=None, help="write the result to this JSON file")
    p.set_defaults(func=_cmd_tune)


def _tune_model(args: argparse.Namespace) -> Any:
    """``--model-run`` / ``--model-json``: the design model to tune on, or None (Table I)."""
    from .model import ArxModel

    if args.model_json is not None:
        try:
            with open(args.model_json, encoding="utf-8") as fh:
                d = json.load(fh)
        except (OSError, ValueError) as exc:
            raise ArgError(f"argument --model-json: not a readable JSON file ({exc})") from None
        where = "argument --model-json"
    elif args.model_run is not None:
        from . import rundata

        try:
            con = rundata.connect_ro(rundata.resolve_db_path(args.db))
        except (FileNotFoundError, ValueError) as exc:
            raise ArgError(f"argument --db: {exc}") from None
        try:
            run = rundata.get_run(con, args.model_run)
        finally:
            con.close()
        if run is None:
            raise ArgError(f"argument --model-run: no run {args.model_run}")
        d = (run.get("summary") or {}).get("identify")
        if not isinstance(d, dict):
            raise ArgError(f"argument --model-run: run {args.model_run} has no identification fit")
        where = "argument --model-run"
    else:
        return None
    try:
        return ArxModel(
            a=tuple(float(x) for x in d["a"]),
            b=tuple(float(x) for x in d["b"]),
            Ts=float(d.get("Ts", 0.005)),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ArgError(f"{where}: a model with a, b (and Ts) ({exc})") from None


def _cmd_tune(args: argparse.Namespace) -> int:
    from contextlib import ExitStack

    from .tune import TUNE_SPACE, CostWeights, DaskExecutor, format_tune, table3_summary, tune

    kind = args.kind
    start = None
    if args.preset is not None:
        start = preset_from_args(args)
        pk = start.kind
        if kind is not None and kind != pk:
            raise ArgError(f"argument --kind: preset {args.preset!r} is a {pk!r} controller")
        if pk not in TUNE_SPACE:
            raise ArgError(f"argument --preset: one of a kind in {', '.join(TUNE_SPACE)}")
    fields = None
    if args.fields:
        fields = [f.strip() for f in args.fields.split(",") if f.strip()]
        k = kind or (start.kind if start is not None else "asmc_hw")
        names = [f.name for f in TUNE_SPACE[k]]
        bad = [f for f in fields if f not in names]
        if bad or not fields:
            raise ArgError(f"argument --fields: among {', '.join(names)} (got {args.fields!r})")
    w = CostWeights()
    weights = CostWeights(
        sat=w.sat if args.w_sat is None else args.w_sat,
        du=w.du if args.w_du is None else args.w_du,
    )
    extra: dict[str, Any] = {} if args.cells is None else {"cells": args.cells}
    model = _tune_model(args)
    with ExitStack() as stack:
        ex = None
        if args.dask is not None:
            ex = stack.enter_context(DaskExecutor(args.dask, args.workers))
            print(f"dask: scheduler {ex.address}", file=sys.stderr)
        best = [math.inf]

        def progress(rec: dict[str, Any]) -> None:
            best[0] = min(best[0], rec["cost"])
            vals = " ".join(f"{k}={v:g}" for k, v in rec["params"].items())
            print(
                f"eval {rec['n']:>4}/{args.budget}  cost {rec['cost']:.4f}  best {best[0]:.4f}  "
                f"{vals}",
                file=sys.stderr,
            )

        result = tune(
            kind=kind,
            preset_name=args.preset,
            start=start,
            plant=args.plant,
            seed=args.seed,
            budget=args.budget,
            quantile=args.quantile,
            n_variants=args.variants,
            fields=fields,
            method=args.method,
            weights=weights,
            duration_s=args.duration,
            executor=ex,
            progress=progress,
            model=model,
            **extra,
        )
    if not args.no_table3:
        result.table3 = {
            "start": table3_summary(result.start),
            "tuned": table3_summary(result.controller),
        }
    print(format_tune(result))
    _write_json(args.json, result.to_dict())
    return 0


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
