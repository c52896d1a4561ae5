"""Closed-loop runs: single (Python floats, the live tick) and vectorised batch (numpy, many runs).

A single run steps :func:`pam_control.loop.tick` and returns a :class:`Trace`. The batch runner
advances many ARX-plant runs at once, one numpy array across runs per quantity: the plant through
:func:`~pam_control.plants.arx.arx_step`, the very function :class:`~pam_control.plants.ArxPlant`
steps on floats, and the law through :func:`~pam_control.controllers.smc.law_batch`, the array
form kept beside the per-tick law (why two forms: that module's docstring); tests hold the batch
equal to the single runs, run by run.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from .controllers import Controller, ControllerConfig, GainError, spec
from .controllers.smc import BatchGains, law_batch
from .loop import TRACE_COLUMNS, Sample, tick
from .metrics import summary
from .model import PAPER_MODEL, ArxModel
from .plants.arx import _NOISE_BLOCK, LOAD_V_PER_KG, arx_step
from .plants.base import Plant
from .references import Reference, Trajectory

__all__ = [
    "BatchResult",
    "Simulator",
    "Trace",
    "simulate",
    "simulate_batch",
]


@dataclass
class Trace:
    """A closed-loop run: the trace columns as arrays, and the parameters used.

    Attributes
    ----------
    columns : dict of str to ndarray
        One array per :data:`~pam_control.loop.TRACE_COLUMNS` entry (deg, V, kg, s).
    Ts : float
        Sample time (s).
    params : dict
        What produced the run (plant, controller settings, reference, ...).
    """

    columns: dict[str, NDArray[Any]]
    Ts: float = 0.005
    params: dict[str, Any] = field(default_factory=dict)

    def __getattr__(self, name: str) -> NDArray[Any]:
        cols = self.__dict__.get("columns")
        if cols is not None and name in cols:
            return cols[name]
        raise AttributeError(name)

    def __len__(self) -> int:
        return len(self.columns["k"])

    def __getitem__(self, name: str) -> NDArray[Any]:
        return self.columns[name]

    @classmethod
    def from_samples(
        cls, samples: Iterable[Sample], Ts: float, params: dict[str, Any] | None = None
    ) -> Trace:
        """Build a trace from :class:`~pam_control.loop.Sample` records."""
        rows = list(samples)
        cols: dict[str, NDArray[Any]] = {}
        for i, name in enumerate(TRACE_COLUMNS):
            dtype = np.int64 if name == "k" else np.float64
            cols[name] = np.fromiter((r[i] for r in rows), dtype=dtype, count=len(rows))
        return cls(cols, Ts, dict(params or {}))

    @classmethod
    def concat(cls, traces: Sequence[Trace]) -> Trace:
        """Join consecutive traces (chunks of one run)."""
        if not traces:
            raise ValueError("nothing to concatenate")
        cols = {n: np.concatenate([t.columns[n] for t in traces]) for n in TRACE_COLUMNS}
        return cls(cols, traces[0].Ts, dict(traces[0].params))

    def metrics(self, start_s: float, u_max: float = 2.0) -> dict[str, float]:
        """:func:`pam_control.metrics.summary` from ``start_s`` (s) to the end."""
        return summary(self.columns, self.Ts, start_s, u_max)

    def to_csv(self, dest: str | Path | IO[str]) -> None:
        """Write the trace CSV (header row, contract columns, one row per tick).

        ``p_true`` is left empty where the plant does not know it (NaN).
        """
        if isinstance(dest, str | Path):
            with open(dest, "w", newline="") as fh:
                self._write(fh)
        else:
            self._write(dest)

    def _write(self, fh: IO[str]) -> None:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(TRACE_COLUMNS)
        cols = [self.columns[n] for n in TRACE_COLUMNS]
        for row in zip(*cols, strict=True):
            out: list[str] = [str(int(row[0]))]
            for v in row[1:]:
                fv = float(v)
                out.append("" if math.isnan(fv) else repr(fv))
            w.writerow(out)

    def to_csv_string(self) -> str:
        """The trace CSV as a string."""
        buf = io.StringIO()
        self._write(buf)
        return buf.getvalue()

    @classmethod
    def from_csv(cls, src: str | Path | IO[str], Ts: float | None = None) -> Trace:
        """Read a trace CSV; the columns must be the contract's, in order.

        Raises
        ------
        ValueError
            If the header is not the trace header or a value is not a number.
        """
        if isinstance(src, str | Path):
            with open(src, newline="") as fh:
                return cls._read(fh, Ts)
        return cls._read(src, Ts)

    @classmethod
    def _read(cls, fh: IO[str], Ts: float | None) -> Trace:
        r = csv.reader(fh)
        header = next(r, None)
        if header is None or tuple(h.strip() for h in header) != TRACE_COLUMNS:
            raise ValueError("not a trace CSV: header must be " + ",".join(TRACE_COLUMNS))
        data: list[list[float]] = [[] for _ in TRACE_COLUMNS]
        for lineno, row in enumerate(r, start=2):
            if not row:
                continue
            if len(row) != len(TRACE_COLUMNS):
                raise ValueError(f"line {lineno}: expected {len(TRACE_COLUMNS)} fields")
            for i, v in enumerate(row):
                try:
                    data[i].append(float(v) if v != "" else math.nan)
                except ValueError:
                    raise ValueError(
                        f"line {lineno}: {TRACE_COLUMNS[i]}={v!r} is not a number"
                    ) from None
        cols: dict[str, NDArray[Any]] = {}
        for name, vals in zip(TRACE_COLUMNS, data, strict=True):
            cols[name] = np.asarray(vals, dtype=np.int64 if name == "k" else np.float64)
        if Ts is None:
            t, k = cols["t"], cols["k"]
            Ts = float((t[-1] - t[0]) / (k[-1] - k[0])) if len(k) > 1 and k[-1] != k[0] else 0.005
        return cls(cols, Ts, {})


class Simulator:
    """A closed loop that can be run in chunks; state carries over between chunks.

    Parameters
    ----------
    plant : Plant
        The rig (simulated).
    controller : Controller
        The law (any kind).
    reference : Trajectory
        The trajectory.
    load_events : sequence of (float, float)
        ``(t_s, mass_kg)`` load steps, applied at the first tick with ``k Ts >= t_s``.
    """

    def __init__(
        self,
        plant: Plant,
        controller: Controller,
        reference: Trajectory,
        load_events: Sequence[tuple[float, float]] = (),
    ) -> None:
        self.plant = plant
        self.controller = controller
        self.reference = reference
        Ts = plant.Ts
        self._events = sorted((max(0, math.ceil(t / Ts - 1e-9)), m) for t, m in load_events)
        self.k = 0

    def run(self, n_ticks: int) -> Trace:
        """Run ``n_ticks`` more ticks and return them as a trace."""
        if n_ticks < 0:
            raise ValueError(f"n_ticks must be >= 0 (got {n_ticks})")
        plant, ctrl, ref = self.plant, self.controller, self.reference
        events = self._events
        out: list[Sample] = []
        append = out.append
        k = self.k
        for k in range(self.k, self.k + n_ticks):
            while events and events[0][0] <= k:
                plant.set_load(events.pop(0)[1])
            append(tick(k, plant, ctrl, ref))
        self.k = self.k + n_ticks
        return Trace.from_samples(out, plant.Ts)


def simulate(
    plant: Plant,
    controller: Controller,
    reference: Trajectory,
    duration_s: float,
    load_events: Sequence[tuple[float, float]] = (),
) -> Trace:
    """One closed-loop run of ``duration_s`` seconds (``round(duration_s / Ts)`` ticks).

    Returns
    -------
    Trace
        With ``params`` recording the controller settings and the reference.
    """
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ValueError(f"duration_s must be > 0 s (got {duration_s})")
    sim = Simulator(plant, controller, reference, load_events)
    trace = sim.run(round(duration_s / plant.Ts))
    trace.params = {
        "plant": plant.name,
        "controller": controller.config.to_dict(),
        "reference": reference.to_dict() if isinstance(reference, Reference) else None,
        "load_events": list(load_events),
        "duration_s": duration_s,
    }
    return trace


@dataclass
class BatchResult:
    """Metrics of a batch of runs (one entry per run), and the recorded arrays if asked.

    Attributes
    ----------
    rmse_deg, max_abs_e_deg : ndarray
        Over the window ``t >= window_start_s``.
    diverged : ndarray of bool
        A non-finite value or |theta| > 180 deg at some tick.
    saturated_fraction : ndarray
        Over the window: the fraction of ticks whose unclipped command exceeded the run's
        ``u_max`` (as :func:`pam_control.metrics.saturated_fraction`).
    chattering_v : ndarray
        Over the window: mean |u_k - u_{k-1}| (V per tick, as
        :func:`pam_control.metrics.chattering_index`).
    record : dict of str to ndarray
        ``(n_runs, n_ticks)`` arrays of theta, e, s, p_hat, u_raw, u when ``record=True``.
    """

    configs: list[ControllerConfig]
    rmse_deg: NDArray[np.float64]
    max_abs_e_deg: NDArray[np.float64]
    diverged: NDArray[np.bool_]
    window_start_s: float
    n_ticks: int
    saturated_fraction: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    chattering_v: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    record: dict[str, NDArray[np.float64]] = field(default_factory=dict)


def simulate_batch(
    configs: Sequence[ControllerConfig],
    reference: Reference,
    duration_s: float,
    plant_models: ArxModel | Sequence[ArxModel] = PAPER_MODEL,
    design_model: ArxModel = PAPER_MODEL,
    load_kg: float = 0.0,
    load_at_s: float | None = None,
    noise_std_deg: float = 0.0,
    seeds: Sequence[int | None] | None = None,
    window_start_s: float = 0.0,
    record: bool = False,
) -> BatchResult:
    """Advance many ARX-plant closed loops at once, vectorised across runs.

    Each run ``i`` equals ``simulate(ArxPlant(plant_models[i], noise_std_deg=..., seed=seeds[i]),
    SlidingModeController(configs[i], design_model), reference, duration_s)`` tick for tick.
    It vectorises the paper's law (kinds ``asmc`` and ``smc``, paper and safe mode); the other
    kinds (``KindSpec.batched`` False) run one by one through :func:`simulate`.

    Parameters
    ----------
    configs : sequence of ControllerConfig
        One per run (kinds and modes may differ).
    reference : Reference
        The trajectory, shared.
    duration_s : float
        Run length (s).
    plant_models : ArxModel or sequence of ArxModel
        True plant, shared or one per run.
    design_model : ArxModel
        The model the law uses.
    load_kg, load_at_s : float
        Load mass (kg); present from the start when ``load_at_s`` is None, else stepped in at
        that time (s).
    noise_std_deg : float
        Potentiometer noise (deg).
    seeds : sequence of int or None
        Noise seeds, one per run.
    window_start_s : float
        Start of the metric window (s).
    record : bool
        Keep the per-tick arrays (memory: 6 x n_runs x n_ticks floats).

    Returns
    -------
    BatchResult
    """
    n = len(configs)
    if n == 0:
        raise ValueError("no runs")
    for c in configs:
        if not spec(c.kind).batched or not isinstance(c, ControllerConfig):
            raise GainError("type", c.kind, "a kind the batch runner vectorises ('asmc', 'smc')")
    if not (math.isfinite(duration_s) and duration_s > 0.0):
        raise ValueError(f"duration_s must be > 0 s (got {duration_s})")
    Ts = design_model.Ts
    n_ticks = round(duration_s / Ts)
    models = [plant_models] * n if isinstance(plant_models, ArxModel) else list(plant_models)
    if len(models) != n:
        raise ValueError("plant_models must have one model per run")
    pa1 = np.array([m.a[0] for m in models])
    pa2 = np.array([m.a[1] for m in models])
    pb1 = np.array([m.b[0] for m in models])
    pb2 = np.array([m.b[1] for m in models])
    g = BatchGains.from_configs(configs, design_model)

    t = np.arange(n_ticks + 1) * Ts
    r_all = [reference.value(float(x)) for x in t]  # Python floats: cheaper scalars per tick

    noise: NDArray[np.float64] | None = None
    if noise_std_deg > 0.0:
        seeds_l = list(seeds) if seeds is not None else [None] * n
        if len(seeds_l) != n:
            raise ValueError("seeds must have one entry per run")
        nblocks = -(-n_ticks // _NOISE_BLOCK)
        # tick-major (n_ticks x n): a tick reads one contiguous row, not a column n_ticks apart
        noise = np.empty((n_ticks, n))
        for i, sd in enumerate(seeds_l):
            rng = np.random.default_rng(sd)
            blocks = [rng.standard_normal(_NOISE_BLOCK) for _ in range(nblocks)]
            noise[:, i] = np.concatenate(blocks)[:n_ticks] * noise_std_deg

    d_load = -LOAD_V_PER_KG * float(load_kg)
    k_load = 0 if load_at_s is None else max(0, math.ceil(load_at_s / Ts - 1e-9))

    y = np.zeros(n)
    y_prev = np.zeros(n)
    u_prev_plant = np.zeros(n)
    d_prev = d_load if load_at_s is None else 0.0
    e_prev = np.zeros(n)
    p_prev = np.zeros(n)
    u_prev = np.zeros(n)
    ym_prev = np.zeros(n)
    sum_e2 = np.zeros(n)
    max_e = np.zeros(n)
    count = 0
    n_sat = np.zeros(n)
    sum_du = np.zeros(n)
    # the largest |theta| read; NaN once a reading was NaN (maximum propagates it): a run
    # diverged when it is not <= 180 deg at the end, the per-tick test done once
    max_abs_y = np.zeros(n)
    rec: dict[str, NDArray[np.float64]] = {}
    if record:
        for name in ("theta", "e", "s", "p_hat", "u_raw", "u"):
            rec[name] = np.empty((n, n_ticks))
    k_win = max(0, math.ceil(window_start_s / Ts - 1e-9))

    with np.errstate(all="ignore"):
        for k in range(n_ticks):
            # y is never written in place (each tick makes a new array), so no copies
            ym = y + noise[k] if noise is not None else y
            if k == 0:
                ym_prev = ym
            e, s, p_hat, u_raw, u = law_batch(
                g, r_all[k], r_all[k + 1], ym, ym_prev, e_prev, p_prev, u_prev
            )
            if record:
                rec["theta"][:, k] = ym
                rec["e"][:, k] = e
                rec["s"][:, k] = s
                rec["p_hat"][:, k] = p_hat
                rec["u_raw"][:, k] = u_raw
                rec["u"][:, k] = u
            if k >= k_win:
                sum_e2 += e * e
                np.maximum(max_e, np.abs(e), out=max_e)
                n_sat += np.abs(u_raw) > g.u_max
                if count:  # du within the window, as chattering_index over the window's u
                    sum_du += np.abs(u - u_prev)
                count += 1
            np.maximum(max_abs_y, np.abs(ym), out=max_abs_y)
            # plant: the per-tick plant's own equation, on arrays
            d = d_load if k >= k_load else 0.0
            y_next, _ = arx_step(y, y_prev, u, u_prev_plant, d, d_prev, pa1, pa2, pb1, pb2)
            y_prev = y
            y = y_next
            u_prev_plant = u
            d_prev = d
            # controller memory
            e_prev = e
            p_prev = p_hat
            u_prev = u
            ym_prev = ym
    rmse_v = np.sqrt(sum_e2 / max(count, 1))
    bad = ~(max_abs_y <= 180.0) | ~np.isfinite(rmse_v)
    return BatchResult(
        configs=list(configs),
        rmse_deg=rmse_v,
        max_abs_e_deg=max_e,
        diverged=bad,
        window_start_s=window_start_s,
        n_ticks=n_ticks,
        saturated_fraction=n_sat / max(count, 1),
        chattering_v=sum_du / max(count - 1, 1),
        record=rec,
    )
