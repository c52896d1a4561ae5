"""The auto-tuner: gains of one controller kind that minimise a robust Table III cost.

The cost of a candidate setting (docs/tuning.md states it in full):

1. Every **cell** is one of Table III's rows (:data:`pam_control.studies.TABLE3_CELLS`: pure
   sine 0.1 / 0.5 / 0.8 Hz, mixed sine 0.05 / 0.25 / 0.4 Hz, 20 deg, Table III's run length and
   steady-state window), run on one **variant** of the plant. Its score is::

       rmse_deg / paper_asmc_rmse_deg + w_sat * saturated_fraction + w_du * mean_abs_du_v

   (RMSE over the paper's ASMC value for the cell, the fraction of ticks saturated, the mean
   |du| per tick in V); a diverged run scores :data:`DIVERGED_SCORE`.
2. A variant's score is the mean of its cells' scores.
3. The candidate's cost is a high quantile of the variants' scores (the worst, by default):
   a setting is as good as it is on the variants it does worst on, not on average.

The **variants** (:func:`draw_variants`): the plant as named at 0 kg and at 5 kg (Table III's
two loads), then ``n`` drawn with a seed from a stated spread of sensor noise, valve dead time,
actuator gain, joint damping and load (0-10 kg). The same variants score the start (the preset)
and every candidate.

The optimiser (scipy.optimize) works in a normalised space: each tuned field (:data:`TUNE_SPACE`,
within its :class:`~pam_control.controllers.Param` bounds) maps [0, 1] onto a range, on a log
scale for rates and gains. Nelder-Mead starts from the preset (the default: few evaluations, a
descent from a known-good point); differential evolution (``polish=False``, seeded) searches
the whole box and evaluates a generation at a time. Each candidate's value is rounded to 4
significant digits before it is run, so the JSON carries what was scored.

Evaluation is split into one task per (candidate, variant, cell) -- a pure function of its
arguments, :func:`evaluate_cell` -- and run by an executor: in process (:class:`LocalExecutor`)
or on a Dask cluster (:class:`DaskExecutor`). Tasks are gathered in submission order and the
optimiser sees a whole batch at once, so the sequence of candidates, and the result, do not
depend on where or in what order the tasks finished.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .controllers import ConfigBase, config_from_dict, make_controller, preset, spec
from .executors import DaskExecutor, Executor, LocalExecutor
from .metrics import steady_state_start_s
from .model import PAPER_MODEL, ArxModel
from .plants.base import Plant
from .plants.twin import DEFAULT_PARAMS, ITV2030_PARAMS, TwinParams, TwinPlant
from .plants.wrappers import InputGain
from .references import Reference
from .simulate import simulate
from .studies import PAPER_TABLE3, TABLE3_CELLS, default_duration_s, run_table3

__all__ = [
    "DEFAULT_BUDGET",
    "DEFAULT_VARIANTS",
    "DIVERGED_SCORE",
    "TUNE_PLANTS",
    "TUNE_SPACE",
    "CostWeights",
    "DaskExecutor",
    "Executor",
    "LocalExecutor",
    "ModelVariant",
    "TuneField",
    "TuneResult",
    "Variant",
    "aggregate",
    "candidate_figures",
    "cell_score",
    "draw_model_variants",
    "draw_variants",
    "evaluate_cell",
    "format_tune",
    "model_from_dict",
    "parse_cells",
    "table3_summary",
    "tune",
]

#: The plants a tune runs on: the twins, whose parameters the variants change.
TUNE_PLANTS: dict[str, TwinParams] = {"twin": DEFAULT_PARAMS, "twin-itv": ITV2030_PARAMS}

#: Evaluations (candidates scored) by default: 40 at 7.5 s each in process with all 6 cells and
#: 6 variants is 5 minutes on an idle core, under 10 on a shared 2-CPU machine; 60 took longer
#: than 10 minutes there (docs/tuning.md section 5).
DEFAULT_BUDGET = 40

#: Drawn variants by default (beside the two nominal ones).
DEFAULT_VARIANTS = 4

#: Nelder-Mead's first step along each normalised axis: 0.06, a factor 1.2 on lam or k_s (their
#: range spans 20x); the hardware preset's loop rings on twin-itv from 14 rad/s against its 12.
_STEP = 0.06

#: A cell's score when the run diverged (the joint beyond 180 deg or a non-finite error).
DIVERGED_SCORE = 100.0


@dataclass(frozen=True)
class TuneField:
    """One tuned field and its search range (within the field's :class:`Param` bounds).

    Attributes
    ----------
    name : str
        The settings field.
    lo, hi : float
        The range searched, in the field's unit.
    log : bool
        Search on a log scale (for rates and gains spanning decades).
    """

    name: str
    lo: float
    hi: float
    log: bool = True

    def decode(self, z: float) -> float:
        """The value (field's unit) at ``z`` in [0, 1], to 4 significant digits."""
        z = min(max(float(z), 0.0), 1.0)
        if self.log:
            v = math.exp(math.log(self.lo) + z * (math.log(self.hi) - math.log(self.lo)))
        else:
            v = self.lo + z * (self.hi - self.lo)
        return float(f"{v:.4g}")

    def encode(self, value: float) -> float:
        """The normalised coordinate of ``value``, clipped to [0, 1]."""
        v = min(max(float(value), self.lo), self.hi)
        if self.log:
            return (math.log(v) - math.log(self.lo)) / (math.log(self.hi) - math.log(self.lo))
        return (v - self.lo) / (self.hi - self.lo)


#: Per kind, the fields tuned by default and their ranges. Left out on purpose: ``delay_ticks``
#: (the rig's dead time, measured, not a gain), ``u_max`` and ``slew_v_per_s`` (safety limits),
#: ``mode``, and ``eta`` / ``boundary_layer`` of ``asmc_hw`` (the switching term, off in the
#: preset: docs/design.md section 6 found it does not earn its place).
TUNE_SPACE: dict[str, tuple[TuneField, ...]] = {
    "asmc_hw": (
        TuneField("lam", 2.0, 40.0),
        TuneField("k_s", 2.0, 40.0),
        TuneField("dist_rate", 0.05, 50.0),
        TuneField("model_rate", 1.0, 2000.0),
    ),
    "pid2dof": (
        TuneField("kp", 0.005, 1.0),
        TuneField("ki", 0.01, 20.0),
        TuneField("kd", 1.0e-4, 0.05),
        TuneField("tau_d", 0.002, 0.2),
    ),
    "asmc": (
        TuneField("k_sw", 0.01, 5.0),
        TuneField("alpha", 0.01, 0.99, log=False),
        TuneField("phi", 0.001, 1.0),
    ),
    "smc": (
        TuneField("k_sw", 0.01, 5.0),
        TuneField("alpha", 0.01, 0.99, log=False),
    ),
}


@dataclass(frozen=True)
class CostWeights:
    """The penalties of a cell's score beside its RMSE ratio.

    Attributes
    ----------
    sat : float
        Per unit of saturated fraction: 5, so 5 % of ticks saturated (the command-health amber
        level) costs 0.25, a quarter of the paper's error.
    du : float
        Per V of mean |du| per tick: 2, so the 0.1 V amber level costs 0.2; the hardware preset's
        0.016 V costs 0.03.
    """

    sat: float = 5.0
    du: float = 2.0


@dataclass(frozen=True)
class Variant:
    """One plant a candidate is scored on: the named twin with some parameters changed.

    Attributes
    ----------
    label : str
        For tables.
    load_kg : float
        Load from the start (kg).
    input_gain : float
        Factor on the actuator's gain (:class:`~pam_control.plants.wrappers.InputGain`; 1: none).
    noise_std_deg : float
        Potentiometer noise (deg, 1 sigma).
    dead_time_s : float
        Valve dead time (s), whole milliseconds.
    damping_scale : float
        Factor on the joint's viscous damping (-).
    seed : int
        The plant's noise seed.
    """

    label: str
    load_kg: float
    input_gain: float
    noise_std_deg: float
    dead_time_s: float
    damping_scale: float
    seed: int

    def make_plant(self, plant: str) -> Plant:
        """This variant of the twin ``plant`` (one of :data:`TUNE_PLANTS`), at rest."""
        base = TUNE_PLANTS[plant]
        params = dataclasses.replace(
            base,
            noise_std_deg=self.noise_std_deg,
            dead_time_s=self.dead_time_s,
            viscous_nms=base.viscous_nms * self.damping_scale,
        )
        p: Plant = TwinPlant(load_kg=self.load_kg, seed=self.seed, params=params, name=plant)
        return InputGain(p, self.input_gain) if self.input_gain != 1.0 else p

    def to_dict(self) -> dict[str, Any]:
        """The variant as JSON."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class ModelVariant:
    """One plant a candidate is scored on: an identified model with some parameters changed.

    What commissioning tunes on (:func:`draw_model_variants`): a rig is not one of the twins,
    so its variants are of the second-order model identified on it, with its dead time, as an
    ARX(2, 2) plant (:class:`~pam_control.plants.arx.ArxPlant`) behind the input delay.

    Attributes
    ----------
    label : str
        For tables.
    load_kg : float
        Load from the start (kg; the ARX plant's load offset).
    K : float
        Static gain (deg/V).
    wn : float
        Natural frequency (rad/s).
    zeta : float
        Damping ratio (-).
    nk : int
        Input delay (ticks).
    noise_std_deg : float
        Potentiometer noise (deg, 1 sigma).
    Ts : float
        Sample period (s).
    seed : int
        The plant's noise seed.
    """

    label: str
    load_kg: float
    K: float
    wn: float
    zeta: float
    nk: int
    noise_std_deg: float
    Ts: float
    seed: int

    def make_plant(self, plant: str = "model") -> Plant:
        """This variant at rest (``plant`` is ignored: the model is the plant)."""
        from .model import zoh
        from .plants.arx import ArxPlant
        from .plants.rigfaults import InputDelay

        model = zoh(self.K, self.wn, self.zeta, self.Ts)
        p: Plant = ArxPlant(
            model, load_kg=self.load_kg, noise_std_deg=self.noise_std_deg, seed=self.seed
        )
        return InputDelay(p, self.nk) if self.nk > 0 else p

    def to_dict(self) -> dict[str, Any]:
        """The variant as JSON."""
        return dataclasses.asdict(self)


def draw_model_variants(
    K: float,
    wn: float,
    zeta: float,
    nk: int,
    noise_std_deg: float,
    Ts: float = 0.005,
    n: int = DEFAULT_VARIANTS,
    seed: int = 0,
) -> tuple[ModelVariant, ...]:
    """The identified model at 0 and 5 kg, then ``n`` variants around it drawn with ``seed``.

    Each drawn variant takes, independently: load uniform in [0, 10] kg (0.1 kg steps), gain
    K times a factor uniform in [0.85, 1.15], wn times one in [0.85, 1.15], zeta times one in
    [0.8, 1.2], the input delay plus a whole number of ticks uniform in [-1, +2] (not below 0),
    and the sensor noise times a factor log-uniform in [0.5, 2]: an identification's
    uncertainty and a day's drift, wider than the fits' standard errors.

    Parameters
    ----------
    K, wn, zeta : float
        The identified model (deg/V, rad/s, -); K and wn > 0, zeta > 0.
    nk : int
        Its input delay (ticks, >= 0).
    noise_std_deg : float
        The sensor noise measured at rest (deg, 1 sigma, >= 0).
    Ts : float
        Sample period (s).
    n : int
        Drawn variants (>= 0).
    seed : int
        Seed of the draw.

    Raises
    ------
    ValueError
        A parameter out of its bounds (named).
    """
    for name, v in (("K", K), ("wn", wn), ("zeta", zeta), ("Ts", Ts)):
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"{name} must be finite and > 0 (got {v!r})")
    if not (isinstance(nk, int) and nk >= 0):
        raise ValueError(f"nk must be an integer >= 0 (got {nk!r})")
    if not (math.isfinite(noise_std_deg) and noise_std_deg >= 0.0):
        raise ValueError(f"noise_std_deg must be >= 0 (got {noise_std_deg!r})")
    if n < 0:
        raise ValueError(f"n must be >= 0 (got {n})")
    rng = np.random.default_rng(seed)
    seeds = [int(s) for s in rng.integers(0, 2**31 - 1, size=n + 2)]
    out = [
        ModelVariant("model 0 kg", 0.0, K, wn, zeta, nk, noise_std_deg, Ts, seeds[0]),
        ModelVariant("model 5 kg", 5.0, K, wn, zeta, nk, noise_std_deg, Ts, seeds[1]),
    ]
    for i in range(n):
        load = round(float(rng.uniform(0.0, 10.0)), 1)
        g = round(float(rng.uniform(0.85, 1.15)), 3)
        w = round(float(rng.uniform(0.85, 1.15)), 3)
        z = round(float(rng.uniform(0.8, 1.2)), 3)
        dk = max(0, nk + int(rng.integers(-1, 3)))
        noise = round(noise_std_deg * float(math.exp(rng.uniform(math.log(0.5), math.log(2.0)))), 4)
        label = (
            f"#{i + 1}: {load:g} kg, K x{g:g}, wn x{w:g}, zeta x{z:g}, {dk} ticks, {noise:g} deg"
        )
        out.append(ModelVariant(label, load, K * g, wn * w, zeta * z, dk, noise, Ts, seeds[i + 2]))
    return tuple(out)


def draw_variants(plant: str, n: int = DEFAULT_VARIANTS, seed: int = 0) -> tuple[Variant, ...]:
    """The nominal plant at 0 and 5 kg, then ``n`` variants drawn with ``seed``.

    Each drawn variant takes, independently: load uniform in [0, 10] kg (0.1 kg steps), actuator
    gain uniform in [0.85, 1.15], sensor noise log-uniform in [0.01, 0.1] deg, the plant's valve
    dead time plus a whole number of ms uniform in [-5, +10] (not below 0), and the joint's
    viscous damping times a factor log-uniform in [0.7, 1.5]. Every variant has its own noise
    seed, drawn too.

    Parameters
    ----------
    plant : {"twin", "twin-itv"}
        The twin the variants are of.
    n : int
        Drawn variants (>= 0).
    seed : int
        Seed of the draw.

    Raises
    ------
    ValueError
        For an unknown plant or a negative ``n``.
    """
    if plant not in TUNE_PLANTS:
        raise ValueError(f"plant must be one of {', '.join(TUNE_PLANTS)} (got {plant!r})")
    if n < 0:
        raise ValueError(f"n must be >= 0 (got {n})")
    base = TUNE_PLANTS[plant]
    rng = np.random.default_rng(seed)
    seeds = [int(s) for s in rng.integers(0, 2**31 - 1, size=n + 2)]
    out = [
        Variant(f"{plant} 0 kg", 0.0, 1.0, base.noise_std_deg, base.dead_time_s, 1.0, seeds[0]),
        Variant(f"{plant} 5 kg", 5.0, 1.0, base.noise_std_deg, base.dead_time_s, 1.0, seeds[1]),
    ]
    base_ms = round(1000.0 * base.dead_time_s)
    for i in range(n):
        load = round(float(rng.uniform(0.0, 10.0)), 1)
        gain = round(float(rng.uniform(0.85, 1.15)), 3)
        noise = round(float(math.exp(rng.uniform(math.log(0.01), math.log(0.1)))), 4)
        dead_ms = max(0, base_ms + int(rng.integers(-5, 11)))
        damp = round(float(math.exp(rng.uniform(math.log(0.7), math.log(1.5)))), 3)
        label = (
            f"#{i + 1}: {load:g} kg, gain {gain:g}, noise {noise:g} deg, "
            f"{dead_ms} ms, damping x{damp:g}"
        )
        out.append(Variant(label, load, gain, noise, dead_ms / 1000.0, damp, seeds[i + 2]))
    return tuple(out)


def parse_cells(text: str) -> tuple[tuple[str, float], ...]:
    """Table III rows from ``"pure:0.8,mixed:0.4"`` (``pure_sine``/``mixed_sine`` also accepted).

    Raises
    ------
    ValueError
        Naming the rows that are Table III's, for anything else.
    """
    allowed = ", ".join(f"{s.split('_')[0]}:{f:g}" for s, f in TABLE3_CELLS)
    out: list[tuple[str, float]] = []
    for part in text.split(","):
        sig, _, freq = part.strip().partition(":")
        sig = {"pure": "pure_sine", "mixed": "mixed_sine"}.get(sig, sig)
        try:
            f = float(freq)
        except ValueError:
            f = math.nan
        cell = next((c for c in TABLE3_CELLS if c[0] == sig and math.isclose(c[1], f)), None)
        if cell is None:
            raise ValueError(f"{part.strip()!r} is not a Table III row (one of {allowed})")
        if cell not in out:
            out.append(cell)
    return tuple(out)


def model_from_dict(d: Mapping[str, Any] | None) -> ArxModel:
    """A design model from its JSON form (``a``, ``b``, ``Ts``); None: Table I."""
    if d is None:
        return PAPER_MODEL
    return ArxModel(
        a=tuple(float(x) for x in d["a"]),
        b=tuple(float(x) for x in d["b"]),
        Ts=float(d.get("Ts", PAPER_MODEL.Ts)),
    )


def evaluate_cell(
    body: Mapping[str, Any],
    plant: str,
    variant: Variant | ModelVariant,
    cell: tuple[str, float],
    duration_s: float | None = None,
    model: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """One task: the controller ``body`` on one variant and one Table III row.

    Run as :func:`pam_control.studies.run_table3` runs a cell: 20 deg reference, its run
    length (``duration_s`` or :func:`~pam_control.studies.default_duration_s`) and
    steady-state window.

    Parameters
    ----------
    body : mapping
        Controller settings as JSON (``type`` and fields).
    plant : {"twin", "twin-itv"}
        The twin.
    variant : Variant
        Which variant of it.
    cell : (signal, freq_hz)
        A Table III row.
    duration_s : float or None
        Run length (s); None for Table III's.
    model : mapping or None
        The controller's design model as JSON (``a``, ``b``, ``Ts``); None: Table I.

    Returns
    -------
    dict
        ``rmse_deg``, ``ratio`` (over the paper's ASMC value for the row and the variant's load
        rounded to Table III's 0 or 5 kg), ``saturated_fraction``, ``chattering_v`` (mean |du|
        per tick, V), ``diverged``.
    """
    cfg = config_from_dict(body)
    signal, f = cell
    ref = Reference(signal, 20.0, f)
    dur = duration_s if duration_s is not None else default_duration_s(ref)
    start = steady_state_start_s(dur, ref.period_s)
    tr = simulate(variant.make_plant(plant), make_controller(cfg, model_from_dict(model)), ref, dur)
    with np.errstate(all="ignore"):
        m = tr.metrics(start, float(cfg.u_max))  # type: ignore[attr-defined]
    diverged = not math.isfinite(m["rmse_deg"]) or bool(np.any(np.abs(tr.theta) > 180.0))
    paper = PAPER_TABLE3[(signal, f, 0.0 if variant.load_kg < 2.5 else 5.0, "asmc")]
    return {
        "rmse_deg": m["rmse_deg"],
        "ratio": m["rmse_deg"] / paper,
        "saturated_fraction": m["saturated_fraction"],
        "chattering_v": m["chattering_v"],
        "diverged": diverged,
    }


def cell_score(fig: Mapping[str, Any], weights: CostWeights = CostWeights()) -> float:
    """A cell's score: RMSE ratio + w_sat x saturated fraction + w_du x mean |du| (V/tick)."""
    if fig["diverged"]:
        return DIVERGED_SCORE
    s = fig["ratio"] + weights.sat * fig["saturated_fraction"] + weights.du * fig["chattering_v"]
    return float(s) if math.isfinite(s) else DIVERGED_SCORE


def aggregate(variant_scores: Sequence[float], quantile: float = 1.0) -> float:
    """The cost: the ``quantile`` of the variants' scores (an order statistic, rounding up).

    ``quantile`` 1 is the worst variant; 0.9 of 10 variants is the 9th worst... the 10th
    (``numpy.quantile``, ``method="higher"``), always one variant's score, never a mean.
    """
    return float(np.quantile(np.asarray(variant_scores, dtype=float), quantile, method="higher"))


def candidate_figures(
    bodies: Sequence[Mapping[str, Any]],
    plant: str,
    variants: Sequence[Variant | ModelVariant],
    cells: Sequence[tuple[str, float]],
    executor: Executor,
    duration_s: float | None = None,
    model: Mapping[str, Any] | None = None,
) -> list[list[list[dict[str, Any]]]]:
    """Figures of every body on every variant and cell, as ``[body][variant][cell]``.

    All ``len(bodies) x len(variants) x len(cells)`` tasks go to ``executor`` as one batch;
    ``model`` is the design model's JSON (:func:`evaluate_cell`).
    """
    md = None if model is None else dict(model)
    tasks = [
        (dict(b), plant, v, c, duration_s, md) for b in bodies for v in variants for c in cells
    ]
    flat = executor.map(evaluate_cell, tasks)
    nv, nc = len(variants), len(cells)
    return [
        [flat[(i * nv + j) * nc : (i * nv + j + 1) * nc] for j in range(nv)]
        for i in range(len(bodies))
    ]


def _score(
    figs: Sequence[Sequence[dict[str, Any]]], weights: CostWeights, quantile: float
) -> tuple[float, list[float]]:
    per_variant = [float(np.mean([cell_score(f, weights) for f in row])) for row in figs]
    return aggregate(per_variant, quantile), per_variant


@dataclass
class TuneResult:
    """What :func:`tune` found, and everything needed to check it.

    Attributes
    ----------
    controller : ConfigBase
        The best settings found (the start if nothing beat it).
    start : ConfigBase
        The settings the search started from (the preset).
    cost, start_cost : float
        Their costs on the same variants and cells.
    evaluations : list of dict
        Every candidate scored, in order: ``n``, ``params`` (the tuned fields), ``cost``.
    figures, start_figures : list
        Per variant, per cell: :func:`evaluate_cell`'s figures plus ``score``.
    variant_scores, start_variant_scores : list of float
        Each variant's score.
    settings : dict
        The tune's own settings (plant, kind, preset, seed, budget, method, quantile, weights,
        cells, fields and ranges, duration, executor).
    variants : tuple of Variant or ModelVariant
        The variants.
    """

    controller: ConfigBase
    start: ConfigBase
    cost: float
    start_cost: float
    evaluations: list[dict[str, Any]]
    figures: list[list[dict[str, Any]]]
    start_figures: list[list[dict[str, Any]]]
    variant_scores: list[float]
    start_variant_scores: list[float]
    settings: dict[str, Any]
    variants: tuple[Variant | ModelVariant, ...]
    table3: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form: ``controller`` is a body ``PUT /api/controller`` accepts unchanged."""
        cells = self.settings["cells"]

        def per_variant(
            figs: list[list[dict[str, Any]]], scores: list[float]
        ) -> list[dict[str, Any]]:
            return [
                {
                    "variant": v.label,
                    "score": s,
                    "cells": [
                        {"signal": c[0], "freq_hz": c[1], **f}
                        for c, f in zip(cells, row, strict=True)
                    ],
                }
                for v, s, row in zip(self.variants, scores, figs, strict=True)
            ]

        return {
            "controller": self.controller.to_dict(),
            "cost": self.cost,
            "start_controller": self.start.to_dict(),
            "start_cost": self.start_cost,
            **self.settings,
            "variants": [v.to_dict() for v in self.variants],
            "figures": per_variant(self.figures, self.variant_scores),
            "start_figures": per_variant(self.start_figures, self.start_variant_scores),
            "evaluations": self.evaluations,
            "table3": self.table3,
        }


class _BudgetSpentError(Exception):
    """The evaluation budget is spent."""


def tune(
    kind: str | None = None,
    preset_name: str | None = None,
    plant: str = "twin-itv",
    seed: int = 1,
    budget: int = DEFAULT_BUDGET,
    quantile: float = 1.0,
    cells: Sequence[tuple[str, float]] = TABLE3_CELLS,
    n_variants: int = DEFAULT_VARIANTS,
    fields: Sequence[str] | None = None,
    method: str = "nelder-mead",
    weights: CostWeights = CostWeights(),
    duration_s: float | None = None,
    executor: Executor | None = None,
    progress: Callable[[dict[str, Any]], None] | None = None,
    start: ConfigBase | None = None,
    model: ArxModel | None = None,
    variants: Sequence[Variant | ModelVariant] | None = None,
) -> TuneResult:
    """Tune one controller kind's gains for the worst (or a high quantile) of plant variants.

    Parameters
    ----------
    kind : str, optional
        The controller kind; None: the preset's.
    preset_name : str, optional
        Start from this preset (``hardware`` when neither is given); with ``kind`` alone, from
        the kind's defaults.
    plant : {"twin", "twin-itv"}
        The twin whose variants score a candidate.
    seed : int
        Seeds the variants' draw (and their noise) and differential evolution.
    budget : int
        Candidates scored at most (>= 1), the start included.
    quantile : float
        In (0, 1]: which order statistic of the variants' scores is the cost (1: the worst).
    cells : sequence of (signal, freq_hz)
        Table III rows (all six by default).
    n_variants : int
        Drawn variants beside the two nominal ones (:func:`draw_variants`).
    fields : sequence of str, optional
        Which of the kind's :data:`TUNE_SPACE` fields to tune (all by default).
    method : {"nelder-mead", "de"}
        scipy's Nelder-Mead from the start, or differential evolution (``polish=False``,
        ``seed``, ``updating="deferred"``: a generation per batch).
    weights : CostWeights
        The penalties.
    duration_s : float or None
        Run length per cell (s); None: Table III's.
    executor : Executor, optional
        Where tasks run; in process by default.
    progress : callable, optional
        Called after each evaluation with its record (``n``, ``params``, ``cost``) plus
        ``budget``, ``best_cost`` (the lowest cost so far, the start's included) and
        ``iteration`` (the optimiser's iterations completed: Nelder-Mead steps, or differential
        evolution's generations after the first population). Observes only: the search and
        the result are the same with or without it.
    start : ConfigBase, optional
        Start from these settings instead of the built-in preset ``preset_name`` (a user
        preset's, :mod:`pam_control.userpresets`); ``preset_name`` then only names them.
    model : ArxModel, optional
        The design model every candidate is built on (default Table I): the one in force on the
        rig, or one identified from a run (``pam-control tune --model-run ID``).
    variants : sequence of Variant or ModelVariant, optional
        Score on these plants instead of ``plant``'s drawn variants (``n_variants`` and the
        draw are then unused): commissioning's :func:`draw_model_variants` around the model
        identified on the rig.

    Returns
    -------
    TuneResult

    Raises
    ------
    ValueError
        For a kind without a tuning space, an unknown field, a kind that differs from the
        preset's, or an argument out of bounds (the message names it and its bound).
    """
    import scipy.optimize

    if preset_name is None and kind is None and start is None:
        preset_name = "hardware"
    if start is not None:
        start_cfg: ConfigBase | None = start
    else:
        start_cfg = preset(preset_name).config if preset_name is not None else None
    if kind is None:
        assert start_cfg is not None
        kind = start_cfg.kind
    spec(kind)
    if start_cfg is None:
        start_cfg = spec(kind).default_config()
    elif start_cfg.kind != kind:
        raise ValueError(f"kind {kind!r} differs from preset {preset_name!r}'s ({start_cfg.kind})")
    if kind not in TUNE_SPACE:
        raise ValueError(f"kind must be one of {', '.join(TUNE_SPACE)} (got {kind!r})")
    space = TUNE_SPACE[kind]
    if fields:
        names = [f.name for f in space]
        bad = [f for f in fields if f not in names]
        if bad:
            raise ValueError(f"fields must be among {', '.join(names)} for {kind} (got {bad})")
        space = tuple(f for f in space if f.name in fields)
    if not (isinstance(budget, int) and budget >= 1):
        raise ValueError(f"budget must be an integer >= 1 (got {budget!r})")
    if not (0.0 < quantile <= 1.0):
        raise ValueError(f"quantile must be in (0, 1] (got {quantile})")
    if method not in ("nelder-mead", "de"):
        raise ValueError(f"method must be 'nelder-mead' or 'de' (got {method!r})")
    if not cells:
        raise ValueError("cells must name at least one Table III row")
    ex: Executor = executor if executor is not None else LocalExecutor()
    # The design model every candidate is built on (Table I unless given: an identified one).
    model_d = None if model is None else {"a": list(model.a), "b": list(model.b), "Ts": model.Ts}
    if variants is None:
        drawn: tuple[Variant | ModelVariant, ...] = draw_variants(plant, n_variants, seed)
    else:
        drawn = tuple(variants)
        if not drawn:
            raise ValueError("variants must hold at least one plant")
        plant = "model" if all(isinstance(v, ModelVariant) for v in drawn) else plant
    cells = tuple(cells)

    cache: dict[tuple[float, ...], tuple[float, Any, list[float]]] = {}
    evaluations: list[dict[str, Any]] = []
    best = [math.inf]  # the lowest cost so far, for progress
    it = [0]  # the optimiser's completed iterations, for progress

    def step(*_: Any, **__: Any) -> None:
        """scipy's per-iteration callback: counts, returns None (never stops the search)."""
        it[0] += 1

    def body_of(values: Sequence[float]) -> dict[str, Any]:
        return start_cfg.with_changes(
            **{f.name: v for f, v in zip(space, values, strict=True)}
        ).to_dict()

    def run(batch: Sequence[tuple[float, ...]]) -> list[float]:
        """Score a batch of decoded candidates (cached ones free); in order."""
        todo: list[tuple[float, ...]] = []
        for vals in batch:
            if vals not in cache and vals not in todo:
                todo.append(vals)
        left = budget - len(evaluations)
        if len(todo) > left:
            todo = todo[: max(left, 0)]
        if todo:
            figs = candidate_figures(
                [body_of(v) for v in todo], plant, drawn, cells, ex, duration_s, model_d
            )
            for vals, fg in zip(todo, figs, strict=True):
                cost, per_v = _score(fg, weights, quantile)
                cache[vals] = (cost, fg, per_v)
                rec = {
                    "n": len(evaluations) + 1,
                    "params": {f.name: v for f, v in zip(space, vals, strict=True)},
                    "cost": cost,
                }
                evaluations.append(rec)
                best[0] = min(best[0], cost)
                if progress is not None:
                    progress({**rec, "budget": budget, "best_cost": best[0], "iteration": it[0]})
        if any(v not in cache for v in batch):
            raise _BudgetSpentError
        return [cache[v][0] for v in batch]

    def decode(z: Iterable[float]) -> tuple[float, ...]:
        return tuple(f.decode(x) for f, x in zip(space, z, strict=True))

    # The start: the preset exactly as it is (its values are not rounded or clipped).
    start_vals = tuple(float(getattr(start_cfg, f.name)) for f in space)
    run([start_vals])
    z0 = np.array([f.encode(v) for f, v in zip(space, start_vals, strict=True)])
    d = len(space)
    try:
        if method == "nelder-mead":
            simplex = [z0]
            for i in range(d):
                z = z0.copy()
                z[i] = z[i] + _STEP if z[i] + _STEP <= 1.0 else z[i] - _STEP
                simplex.append(z)
            scipy.optimize.minimize(
                lambda z: run([decode(z)])[0],
                z0,
                method="Nelder-Mead",
                bounds=[(0.0, 1.0)] * d,
                options={
                    "initial_simplex": np.array(simplex),
                    "maxfev": 10 * budget,
                    "xatol": 1e-3,
                    "fatol": 1e-4,
                },
                callback=step,
            )
        else:
            popsize = 5
            n_pop = max(5, popsize * d)
            scipy.optimize.differential_evolution(
                lambda z: run([decode(z)])[0],
                [(0.0, 1.0)] * d,
                x0=z0,
                seed=seed,
                popsize=popsize,
                maxiter=max(0, (budget - 1) // n_pop),
                polish=False,
                updating="deferred",
                workers=lambda fn, zs: run([decode(z) for z in zs]),
                callback=step,
            )
    except _BudgetSpentError:
        pass
    best_vals = min(cache, key=lambda v: (cache[v][0], v != start_vals))
    cost, figs, per_v = cache[best_vals]
    s_cost, s_figs, s_per_v = cache[start_vals]

    def scored(fg: Any) -> list[list[dict[str, Any]]]:
        return [[{**f, "score": cell_score(f, weights)} for f in row] for row in fg]

    settings = {
        "plant": plant,
        "kind": kind,
        "preset": preset_name,
        "seed": seed,
        "budget": budget,
        "method": method,
        "quantile": quantile,
        "weights": dataclasses.asdict(weights),
        "cells": [list(c) for c in cells],
        "fields": [dataclasses.asdict(f) for f in space],
        "duration_s": duration_s,
        "model": model_d if model_d is not None else "paper",
        "executor": getattr(ex, "address", "in-process"),
        "n_evaluations": len(evaluations),
    }
    return TuneResult(
        controller=config_from_dict(body_of(best_vals), whole=True),
        start=start_cfg,
        cost=cost,
        start_cost=s_cost,
        evaluations=evaluations,
        figures=scored(figs),
        start_figures=scored(s_figs),
        variant_scores=per_v,
        start_variant_scores=s_per_v,
        settings=settings,
        variants=drawn,
    )


def table3_summary(
    controller: ConfigBase, plants: Sequence[str] = ("twin", "twin-itv"), seed: int = 0
) -> dict[str, dict[str, float]]:
    """Table III's 12 cells of ``controller`` on each plant: the three worst figures.

    Returns
    -------
    dict
        Per plant: ``worst_ratio`` (RMSE over the paper's ASMC, worst cell),
        ``max_saturated_fraction``, ``max_chattering_v`` (V/tick), ``mean_ratio``.
    """
    out: dict[str, dict[str, float]] = {}
    for p in plants:
        recs = run_table3(plant=p, controller=controller, seed=seed)
        ratios = [
            r["rmse_deg"] / r["paper_rmse_deg"] if not r["diverged"] else math.inf for r in recs
        ]
        out[p] = {
            "worst_ratio": max(ratios),
            "mean_ratio": float(np.mean(ratios)),
            "max_saturated_fraction": max(r["saturated_fraction"] for r in recs),
            "max_chattering_v": max(r["chattering_v"] for r in recs),
        }
    return out


def format_tune(result: TuneResult) -> str:
    """The tuned gains beside the start's, the costs per variant, and Table III of both."""
    s = result.settings
    lines = [
        f"tune {s['kind']} from {s['preset'] or 'defaults'} on {s['plant']}: {s['method']}, "
        f"{s['n_evaluations']} evaluations (budget {s['budget']}), seed {s['seed']}, "
        f"cost = quantile {s['quantile']:g} over {len(result.variants)} variants of the mean "
        f"cell score over {len(s['cells'])} rows (ratio + {s['weights']['sat']:g} sat + "
        f"{s['weights']['du']:g} |du|)",
        f"{'field':<16}{'start':>12}{'tuned':>12}  range",
    ]
    for f in s["fields"]:
        a, b = getattr(result.start, f["name"]), getattr(result.controller, f["name"])
        scale = "log" if f["log"] else "linear"
        lines.append(f"{f['name']:<16}{a:>12.4g}{b:>12.4g}  [{f['lo']:g}, {f['hi']:g}] {scale}")
    lines.append(f"cost: start {result.start_cost:.4f}, tuned {result.cost:.4f}")
    lines.append(f"{'variant':<66}{'start':>9}{'tuned':>9}")
    for v, a, b in zip(
        result.variants, result.start_variant_scores, result.variant_scores, strict=True
    ):
        lines.append(f"{v.label:<66}{a:>9.4f}{b:>9.4f}")
    if result.table3:
        lines.append(
            f"Table III, 12 cells: {'':<8}{'worst ratio':>12}{'sat %':>8}{'|du| V':>9}"
            f"{'mean ratio':>11}"
        )
        for who, by_plant in result.table3.items():
            for p, t in by_plant.items():
                lines.append(
                    f"  {who:<8}{p:<10}{'':>2}{t['worst_ratio']:>12.3f}"
                    f"{100 * t['max_saturated_fraction']:>8.2f}{t['max_chattering_v']:>9.4f}"
                    f"{t['mean_ratio']:>11.3f}"
                )
    return "\n".join(lines)
