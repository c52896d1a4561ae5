"""The studies' text: each study's records as the table the commands print."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from ..model import TABLE1_K_WN_ZETA
from .table3 import PAPER_TABLE3, TABLE3_CELLS, paper_lag_fit

__all__ = [
    "format_ablation",
    "format_error_split",
    "format_preset_table3",
    "format_robustness",
    "format_table3",
    "format_trend_study",
]


def format_error_split(records: Sequence[dict[str, Any]]) -> str:
    """Per cell: the tracking part / the rest (deg) and the equivalent lag (ms), and the paper's.

    The tracking part is the error at the reference's frequencies (what a gain or phase error, or
    a lag, gives); the rest is chattering and noise. Beside them, the paper's SMC and ASMC rows fit
    as a floor plus a lag (:func:`paper_lag_fit`).
    """
    by = {(r["signal"], r["freq_hz"], r["load_kg"], r["controller"]): r for r in records}
    kinds = list(dict.fromkeys(r["controller"] for r in records)) or ["asmc", "smc"]
    cols = [f"{k.upper()} {load:g}kg" for load in (0.0, 5.0) for k in kinds]
    lines = [
        "Error split: tracking part (at the reference's frequencies) / the rest, RMS deg; "
        "[equivalent lag ms]",
        f"{'signal':<11}{'f Hz':>6}  " + "".join(f"{c:>22}" for c in cols),
    ]
    for signal, f in TABLE3_CELLS:
        cells = []
        for load in (0.0, 5.0):
            for kind in kinds:
                r = by.get((signal, f, load, kind))
                if r is None or r.get("tracking_rms_deg") is None:
                    cells.append(f"{'-':>22}")
                    continue
                txt = f"{r['tracking_rms_deg']:.2f}/{r['residual_rms_deg']:.2f} [{r['lag_ms']:.1f}]"
                cells.append(f"{txt:>22}")
        lines.append(f"{signal:<11}{f:>6.2f}  " + "".join(cells))
    fits = []
    for kind in ("asmc", "smc"):
        for load in (0.0, 5.0):
            c, T = paper_lag_fit(kind, load)
            fits.append(f"{kind.upper()} {load:g} kg floor {c:.2f} deg + lag {1000 * T:.0f} ms")
    lines.append("Paper, pure sine, fitted as floor + lag: " + "; ".join(fits))
    return "\n".join(lines)


def format_preset_table3(records: Sequence[dict[str, Any]]) -> str:
    """One controller's 12 cells: RMSE beside the paper's ASMC, the ratio, and what the valves see.

    Per cell: ours / paper's ASMC RMSE (deg), their ratio, the saturated fraction (%), the mean
    |du| per tick (V) and the sign reversals of du per second.
    """
    if not records:
        return "(no records)"
    r0 = records[0]
    name = r0.get("preset") or r0["controller"]
    lines = [
        f"Table III cells, plant={r0['plant']}, controller={name} ({r0['controller']}): "
        "RMSE ours vs the paper's ASMC (deg), ratio; saturated %, mean |du| V/tick, du "
        "reversals /s",
        f"{'signal':<11}{'f Hz':>6}{'kg':>4}  {'ours':>7} {'paper':>6} {'ratio':>6}  "
        f"{'sat %':>6} {'|du| V':>7} {'rev/s':>6}",
    ]
    worst = 0.0
    for r in records:
        rm = r["rmse_deg"]
        ratio = rm / r["paper_rmse_deg"] if rm is not None and math.isfinite(rm) else math.inf
        worst = max(worst, ratio)
        lines.append(
            f"{r['signal']:<11}{r['freq_hz']:>6.2f}{r['load_kg']:>4.0f}  {rm:>7.3f} "
            f"{r['paper_rmse_deg']:>6.1f} {ratio:>6.3f}  {100 * r['saturated_fraction']:>6.2f} "
            f"{r['chattering_v']:>7.4f} {r['du_sign_flips_per_s']:>6.1f}"
        )
    sat = max(r["saturated_fraction"] for r in records)
    du = max(r["chattering_v"] for r in records)
    lines.append(
        f"worst: ratio {worst:.3f}, saturated {100 * sat:.2f} %, mean |du| {du:.4f} V/tick"
    )
    return "\n".join(lines)


def format_table3(records: Sequence[dict[str, Any]]) -> str:
    """Table III layout: per row, ours (RMSE / max |e|) beside the paper's RMSE, in degrees."""
    by = {(r["signal"], r["freq_hz"], r["load_kg"], r["controller"]): r for r in records}
    mode = records[0]["mode"] if records else "?"
    plant = records[0]["plant"] if records else "?"
    bl = records[0].get("boundary_layer") if records else None
    extra = f", boundary layer {bl:g} deg" if bl else ""
    head = (
        f"Table III, plant={plant}, mode={mode}{extra}: RMSE / max|e| in deg, ours vs paper RMSE "
        "(steady-state window)"
    )
    cols = ["ASMC 0kg", "SMC 0kg", "ASMC 5kg", "SMC 5kg"]
    lines = [head, f"{'signal':<11}{'f Hz':>6}  " + "".join(f"{c:>24}" for c in cols)]
    for signal, f in TABLE3_CELLS:
        cells = []
        for load in (0.0, 5.0):
            for kind in ("asmc", "smc"):
                r = by.get((signal, f, load, kind))
                if r is None:
                    cells.append(f"{'-':>24}")
                    continue
                ours = f"{r['rmse_deg']:.2f}/{r['max_abs_e_deg']:.2f}"
                cells.append(f"{ours + ' vs ' + format(r['paper_rmse_deg'], '.1f'):>24}")
        lines.append(f"{signal:<11}{f:>6.2f}  " + "".join(cells))
    return "\n".join(lines)


def format_trend_study(records: Sequence[dict[str, Any]]) -> str:
    """One line per variant: identified (K, wn, zeta), SMC RMSE per frequency and load, ratios.

    The ratios are RMSE(0.8 Hz) / RMSE(0.1 Hz) per load (how much the error grows with
    frequency) and the mean over the three frequencies of RMSE(5 kg) / RMSE(0 kg); the paper's
    are on the last line.
    """

    def row(v: Sequence[float]) -> str:
        return "/".join(f"{x:.2f}" for x in v)

    def ratios(s0: Sequence[float], s5: Sequence[float]) -> str:
        f0, f5 = s0[2] / s0[0], s5[2] / s5[0]
        ld = sum(b / a for a, b in zip(s0, s5, strict=True)) / len(s0)
        return f"{f0:5.2f} {f5:5.2f} {ld:6.2f}"

    lines = [
        "SMC RMSE (deg) at 0.1/0.5/0.8 Hz pure sine, Table II gains; each variant identified as "
        "Table I was",
        f"{'variant':<32}{'K':>6}{'wn':>6}{'zeta':>6}{'fit%':>6}  {'SMC 0 kg':>15}"
        f"{'SMC 5 kg':>16}   0.8/0.1 Hz  5/0 kg",
    ]
    for r in records:
        k = f"{r['K']:.1f}" if r["K"] is not None else "-"
        wn = f"{r['wn']:.2f}" if r["wn"] is not None else "-"
        z = f"{r['zeta']:.2f}" if r["zeta"] is not None else "-"
        mark = "" if r["table1_within_10pct"] else " *"
        lines.append(
            f"{r['label']:<32}{k:>6}{wn:>6}{z:>6}{r['fit_percent']:>6.1f}  "
            f"{row(r['smc_0kg']):>15}{row(r['smc_5kg']):>16}   "
            f"{ratios(r['smc_0kg'], r['smc_5kg'])}{mark}"
        )
    p0 = [PAPER_TABLE3[("pure_sine", f, 0.0, "smc")] for f in (0.1, 0.5, 0.8)]
    p5 = [PAPER_TABLE3[("pure_sine", f, 5.0, "smc")] for f in (0.1, 0.5, 0.8)]
    K1, wn1, z1 = TABLE1_K_WN_ZETA
    lines.append(
        f"{'paper (Table III, Table I)':<32}{K1:>6.1f}{wn1:>6.2f}{z1:>6.2f}{'':>6}  "
        f"{row(p0):>15}{row(p5):>16}   {ratios(p0, p5)}"
    )
    lines.append(
        f"* identified (K, wn, zeta) more than 10 % from Table I's ({K1:g}, {wn1:g}, {z1:g})"
    )
    return "\n".join(lines)


def format_robustness(records: Sequence[dict[str, Any]]) -> str:
    """The robustness table: one row per variant."""
    if not records:
        return "(no records)"
    names = list(records[0]["cells"])
    head = f"{'variant':<30}" + "".join(f"{n:>16}" for n in names)
    head += f"{'worst/paper':>12}{'sat %':>7}{'|du| V':>8}{'rev/s':>7}"
    lines = ["RMSE (deg) per cell; worst ratio to the paper's ASMC; what the valves see", head]
    for r in records:
        row = f"{r['variant']:<30}" + "".join(f"{r['cells'][n]:>16.3f}" for n in names)
        row += (
            f"{r['worst_ratio']:>12.3f}{100 * r['max_saturated_fraction']:>7.2f}"
            f"{r['max_chattering_v']:>8.4f}{r['mean_flips_per_s']:>7.1f}"
        )
        lines.append(row)
    return "\n".join(lines)


def format_ablation(records: Sequence[dict[str, Any]]) -> str:
    """The ablation table: one row per (ablation, plant)."""
    lines = [
        "Ablation of the hardware ASMC: Table III's 12 cells (worst RMSE / paper's ASMC, worst "
        "saturated %, worst mean |du|, mean reversals/s) and a saturating 40 deg square at 10 kg",
        f"{'ablation':<40}{'plant':<10}{'worst/paper':>12}{'sat %':>7}{'|du| V':>8}{'rev/s':>7}"
        f"{'sq RMSE':>9}{'sq over':>9}",
    ]
    for r in records:
        lines.append(
            f"{r['ablation']:<40}{r['plant']:<10}{r['worst_ratio']:>12.3f}"
            f"{100 * r['max_saturated_fraction']:>7.2f}{r['max_chattering_v']:>8.4f}"
            f"{r['mean_flips_per_s']:>7.1f}{r['square_rmse_deg']:>9.2f}"
            f"{r['square_overshoot_deg']:>9.2f}"
        )
    return "\n".join(lines)
