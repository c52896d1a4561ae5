"""Replay a recorded run on a simulated plant, through the live loop's tick.

A run in the database (:mod:`pam_control.runs.data`) holds what a replay needs: its settings at the
start (controller, design model, load, plant), every change with the tick k it applied at, and
each tick's reference. :func:`replay_run` builds the controller from the settings, then ticks a
simulated plant through :func:`pam_control.loop.guarded_tick` -- the function the live loop
runs -- at the run's own ticks ``k_first .. k_last``, applying every recorded event at the
boundary before its tick, as the live loop did:

========== ===================================================================================
event      replay
========== ===================================================================================
load       ``plant.set_load(mass_kg)``
controller the whole settings of the event (``controller``), switched bumplessly
           (:func:`~pam_control.controllers.switch_controller`, as the server does)
model      ``controller.set_model`` with the event's ``a``, ``b``
reference  carried by the reference column (below)
others     (alarms, safety settings, the run's start) not replayed
========== ===================================================================================

**The reference is the recorded one.** The loop's reference at tick k -- the start ramp from the
angle measured at the run's first tick, a reference switched mid-run, a blend -- is what the
``ref`` column recorded, so the replay follows that column (:class:`RecordedReference`, the law's
preview ``r_{k+1}`` included) rather than rebuilding it from settings whose start ramp depended
on a noisy first measurement. Before the run's first tick and after its last the column's end
values hold.

**The plant starts where the run started.** A run starts from wherever the joint was: at rest
after a fresh start, or held at the angle where the last run left it (the valves keep their
command in the safe state and while stopped). For ``settle_s`` before the run's first tick the
replay drives the simulated joint, under the run's load, to the angle the run measured at its
first tick (``start="recorded"``): the run's own law, tracking that angle as a constant
reference, then the law of the run is started bumplessly from the command that holds it there
(as :meth:`~pam_control.controllers.Controller.reset` ``u_prev`` does when the live loop
starts). ``start="rest"`` holds the plant at u = 0 instead (the earlier behaviour: the joint
sags to its open-loop rest; a run that started away from rest then replays with a start-up
transient). An open-loop run (an identification experiment, kind ``identify``) has no law to
replay and is refused.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .controllers import Controller, config_from_dict, make_controller, switch_controller
from .loop import SafePolicy, SafeState, Sample, guarded_tick, hold_tick
from .model import PAPER_MODEL, ArxModel
from .plants.registry import PLANTS, make_plant
from .runs.data import load_run_trace
from .simulate import Trace

__all__ = ["REPLAYED_EVENTS", "RecordedReference", "ReplayError", "ReplayResult", "replay_run"]

#: The event kinds a replay applies (besides ``reference``, carried by the ``ref`` column).
REPLAYED_EVENTS: tuple[str, ...] = ("load", "controller", "model")


class ReplayError(ValueError):
    """A run that cannot be replayed (the message says why, naming the run)."""


class RecordedReference:
    """A trajectory that replays a recorded ``ref`` column: r at ``t = j Ts`` is ``ref[j]``.

    Parameters
    ----------
    ref : array of float
        The reference at each tick of the run (deg), from the run's first tick.
    Ts : float
        Sample time (s).

    Notes
    -----
    ``t`` between ticks (a law's half-tick preview) interpolates linearly; before the first and
    after the last tick the end values hold. A NaN in the column (a tick the recorder lost) is
    filled with the previous finite value.
    """

    __slots__ = ("Ts", "_r")

    def __init__(self, ref: np.ndarray, Ts: float) -> None:
        r = np.asarray(ref, dtype=np.float64).copy()
        if len(r) == 0:
            raise ReplayError("the run has no ticks to replay")
        bad = ~np.isfinite(r)
        if bad.all():
            raise ReplayError("the run's reference column has no finite value")
        if bad.any():  # forward-fill, then back-fill the head
            idx = np.where(~bad, np.arange(len(r)), 0)
            np.maximum.accumulate(idx, out=idx)
            r = r[idx]
            first = int(np.argmax(np.isfinite(r)))
            r[:first] = r[first]
        self._r = r.tolist()
        self.Ts = float(Ts)

    def value(self, t: float) -> float:
        """r(t) (deg)."""
        x = t / self.Ts
        r = self._r
        if x <= 0.0:
            return r[0]
        n = len(r) - 1
        if x >= n:
            return r[n]
        i = round(x)
        if abs(x - i) < 1e-9:
            return r[i]
        j = math.floor(x)
        f = x - j
        return r[j] + (r[j + 1] - r[j]) * f


@dataclass
class ReplayResult:
    """A replay and what it is compared with.

    Attributes
    ----------
    trace : Trace
        The replay, at the run's own ticks (``k``, ``t`` as recorded).
    recorded : Trace
        The recorded run.
    applied : list of dict
        Events applied: ``{"k", "run_tick", "kind", ...}`` (``run_tick`` = k - k_first).
    skipped : list of dict
        Recorded events not replayed (their kind is not in :data:`REPLAYED_EVENTS`).
    comparison : dict
        ``theta_rmse_deg`` (replay vs recorded theta), ``theta_max_abs_deg``, ``e_rmse_deg``,
        ``u_rmse_v``, ``rmse_deg`` (replay's tracking RMSE) and ``recorded_rmse_deg``, over the
        ticks where both are finite.
    """

    trace: Trace
    recorded: Trace
    applied: list[dict[str, Any]] = field(default_factory=list)
    skipped: list[dict[str, Any]] = field(default_factory=list)
    comparison: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The replay as JSON-ready data: parameters, events, comparison and the columns."""
        cols = {
            c: [None if isinstance(v, float) and not math.isfinite(v) else v for v in a.tolist()]
            for c, a in self.trace.columns.items()
        }
        return {
            "params": self.trace.params,
            "applied": self.applied,
            "skipped": self.skipped,
            "comparison": self.comparison,
            "columns": cols,
        }


def _model(d: object) -> ArxModel | None:
    if isinstance(d, Mapping) and "a" in d and "b" in d:
        return ArxModel(a=tuple(d["a"]), b=tuple(d["b"]), Ts=float(d.get("Ts", 0.005)))
    return None


def _rms(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if len(x) else None


def _compare(rep: Trace, rec: Trace) -> dict[str, Any]:
    d_theta = rep.theta - rec.theta
    ok = np.isfinite(d_theta)
    return {
        "ticks": len(rep),
        "theta_rmse_deg": _rms(d_theta),
        "theta_max_abs_deg": float(np.max(np.abs(d_theta[ok]))) if ok.any() else None,
        "e_rmse_deg": _rms(rep.e - rec.e),
        "u_rmse_v": _rms(rep.u - rec.u),
        "rmse_deg": _rms(rep.e),
        "recorded_rmse_deg": _rms(rec.e),
    }


def _drive_to(sim: Any, ctrl: Controller, theta_deg: float, k0: int, n: int) -> float:
    """Track the constant ``theta_deg`` with ``ctrl`` on ``sim`` for ``n`` ticks from ``k0``;
    the command (V) applied at the last of them, which holds the joint there."""
    hold = RecordedReference(np.array([theta_deg]), sim.Ts)
    u = 0.0
    for j in range(n):
        sample, trip = guarded_tick(k0 + j, sim, ctrl, hold, k0)
        if trip is not None:  # the law cannot hold that angle on this plant: hold where it is
            u = trip.safe.command(k0 + j)
            for jj in range(j + 1, n):
                hold_tick(k0 + jj, sim, hold, k0, u)
            return u
        u = sample.u
    return u


def replay_run(
    db_path: str | os.PathLike[str] | None,
    run_id: int,
    plant: str = "twin",
    seed: int | None = 0,
    settle_s: float = 2.0,
    noise_std_deg: float | None = None,
    start: str = "recorded",
) -> ReplayResult:
    """Replay recorded run ``run_id`` on the simulated ``plant`` (see the module docstring).

    Parameters
    ----------
    db_path : path-like or None
        The run database (None: ``$PAM_DB`` or the default).
    run_id : int
        The run.
    plant : {"arx", "twin", "twin-itv"}
        The simulated plant (:data:`~pam_control.plants.registry.PLANTS`).
    seed : int or None
        The plant's noise seed.
    settle_s : float
        Hold at u = 0 before the run's first tick (s), in [0, 60].
    noise_std_deg : float or None
        The plant's potentiometer noise (deg, 1 sigma), in [0, 10]; None: the plant's own.
    start : {"recorded", "rest"}
        Where the plant is at the run's first tick: driven to the recorded first angle during
        ``settle_s`` (default), or held at u = 0 (see the module docstring).

    Returns
    -------
    ReplayResult

    Raises
    ------
    FileNotFoundError, pam_control.runs.data.RunNotFoundError
        No database, no such run.
    ReplayError
        A run without ticks, an open-loop run, or settings that do not make a controller.

    Examples
    --------
    >>> res = replay_run("runs.db", 3, plant="twin")  # doctest: +SKIP
    >>> res.comparison["theta_rmse_deg"]               # doctest: +SKIP
    """
    if plant not in PLANTS:
        raise ReplayError(f"plant must be one of {', '.join(PLANTS)} (got {plant!r})")
    if not (math.isfinite(settle_s) and 0.0 <= settle_s <= 60.0):
        raise ReplayError(f"settle_s must be in [0, 60] s (got {settle_s!r})")
    if noise_std_deg is not None and not (
        math.isfinite(noise_std_deg) and 0.0 <= noise_std_deg <= 10.0
    ):
        raise ReplayError(f"noise_std_deg must be in [0, 10] deg (got {noise_std_deg!r})")
    if start not in ("recorded", "rest"):
        raise ReplayError(f"start must be 'recorded' or 'rest' (got {start!r})")
    rec = load_run_trace(None if db_path is None else str(db_path), run_id)
    p = rec.params
    if len(rec) == 0:
        raise ReplayError(f"run {run_id} has no ticks to replay")
    events = list(p.get("events") or [])
    if p.get("kind") == "identify" or any(e.get("kind") == "open_loop" for e in events):
        raise ReplayError(f"run {run_id} is open loop (an identification run): no law")
    settings = p.get("settings") or {}
    try:
        cfg = config_from_dict(settings.get("controller") or {}, whole=True)
        model = _model(settings.get("model")) or PAPER_MODEL
        ctrl: Controller = make_controller(cfg, model)
    except (ValueError, TypeError, KeyError) as exc:
        raise ReplayError(
            f"run {run_id}: its controller settings do not make a law: {exc}"
        ) from None
    Ts = rec.Ts
    load0 = settings.get("load_kg") or 0.0
    sim = make_plant(plant, load_kg=float(load0), seed=seed, noise_std_deg=noise_std_deg)
    policy = SafePolicy(Ts=Ts)
    k = rec.k
    k_first = int(k[0])
    n = len(rec)
    n_settle = round(settle_s / Ts)
    theta0 = float(rec.theta[0])
    if start == "recorded" and n_settle > 0 and math.isfinite(theta0):
        u_hold = _drive_to(sim, make_controller(cfg, model), theta0, k_first - n_settle, n_settle)
        ctrl.reset(u_prev=u_hold)
    else:
        for j in range(n_settle):
            hold_tick(k_first - 1 - j, sim, RecordedReference(rec.ref[:1], Ts), 0, 0.0)
    traj = RecordedReference(rec.ref, Ts)
    by_tick: dict[int, list[dict[str, Any]]] = {}
    skipped: list[dict[str, Any]] = []
    for ev in events:
        ek = ev.get("k")
        kind = ev.get("kind")
        if (
            not isinstance(ek, int)
            or kind not in REPLAYED_EVENTS
            or not k_first <= ek < k_first + n
        ):
            if kind not in ("run",) and isinstance(ek, int) and k_first <= ek < k_first + n:
                skipped.append(ev)
            continue
        by_tick.setdefault(ek, []).append(ev)
    applied: list[dict[str, Any]] = []
    out: list[Sample] = []
    safe: SafeState | None = None
    recorded_k = k.tolist()
    for kk in recorded_k:
        for ev in by_tick.pop(kk, ()):
            kind = ev["kind"]
            try:
                if kind == "load":
                    sim.set_load(float(ev["mass_kg"]))
                elif kind == "controller":
                    cfg = config_from_dict(ev["controller"], whole=True)
                    ctrl = switch_controller(ctrl, cfg)
                elif kind == "model":
                    m = _model(ev.get("model"))
                    if m is not None:
                        ctrl.set_model(m)
            except (ValueError, TypeError, KeyError) as exc:
                raise ReplayError(f"run {run_id}: event {kind} at k={kk}: {exc}") from None
            applied.append({**ev, "k": kk, "run_tick": kk - k_first})
        if safe is not None:
            out.append(hold_tick(kk, sim, traj, k_first, safe.command(kk)))
            continue
        sample, trip = guarded_tick(kk, sim, ctrl, traj, k_first, policy=policy)
        out.append(sample)
        if trip is not None:
            safe = trip.safe
            applied.append({"k": kk, "run_tick": kk - k_first, "kind": "trip", "reason": str(trip)})
    trace = Trace.from_samples(out, Ts)
    trace.params = {
        "replay_of": run_id,
        "plant": plant,
        "recorded_plant": p.get("plant"),
        "seed": seed,
        "settle_s": settle_s,
        "start": start,
        "theta_start_deg": theta0,
        "noise_std_deg": noise_std_deg,
        "controller": settings.get("controller"),
        "model": settings.get("model"),
        "reference": settings.get("reference"),
        "load_kg": load0,
    }
    return ReplayResult(trace, rec, applied, skipped, _compare(trace, rec))
