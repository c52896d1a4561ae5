"""Declarative experiments: a controller, a reference, a duration and events at exact ticks.

An experiment is data (a TOML file, a JSON file, or the same as JSON over REST: one parser,
:meth:`Experiment.from_dict`, for all three)::

    name = "load-and-gain"          # optional, as is label (both stored with the run)
    duration_s = 10.0
    start_ramp_s = 1.0              # the reference ramps in from the measured angle (0: no ramp)
    plant = "twin"                  # what the file expects to run on (offline: what to simulate)

    [controller]                    # a preset, or a whole controller body ({"type": ..., ...})
    preset = "hardware"

    [reference]                     # as PUT /api/reference; or csv = "r.csv" (columns t, ref:
    kind = "pure_sine"              # a table reference, the file's path from this file's folder)
    amplitude_deg = 20.0
    freq_hz = 0.1

    [[events]]
    t = 5.0                         # run time (s), or k = 1000 (ticks from the run's start)
    load = { mass_kg = 5.0 }

    [[events]]
    t = 8.0
    controller = { lam = 10.0 }     # a patch of the controller in force

An event has exactly one of ``load``, ``controller`` (a patch; with ``type``, another kind),
``reference`` (a whole reference) or ``estop`` (``true``). It applies at the boundary before its
tick ``k = round(t / Ts)``, so tick k is the first with it; events at the same tick apply in the
file's order, at most :data:`EVENTS_PER_TICK_MAX` of them (what the live loop applies at one
tick boundary; docs/server.md, "Bounded work at a tick boundary"). A new reference is blended
in over ``reference_blend_s`` on the run's clock (:class:`Blend`), so a change of frequency or
amplitude does not step. An e-stop ends control at its tick: the rest of the run is the safe
state of :class:`pam_control.loop.SafePolicy`.

:func:`run_offline` runs an experiment through :func:`pam_control.loop.tick` -- the tick the live
server runs -- so the same file gives the same ticks offline and live.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .controllers import (
    ConfigBase,
    GainError,
    config_from_dict,
    make_controller,
    patch_config,
    preset,
    switch_controller,
)
from .loop import CommandMean, SafePolicy, Sample, hold_tick, tick
from .plants.base import Plant, check_load
from .references import Blend, RampIn, Reference, ReferenceError, Trajectory, read_table_csv
from .runs.schema import LABEL_MAX_CHARS
from .simulate import Trace
from .userpresets import PresetsFileError, PresetsSource, resolve_preset

__all__ = [
    "EVENTS_PER_TICK_MAX",
    "EVENT_KINDS",
    "Blend",
    "Event",
    "Experiment",
    "ExperimentError",
    "run_offline",
]

#: What an event may change.
EVENT_KINDS: tuple[str, ...] = ("load", "controller", "reference", "estop")
#: Longest experiment (s): a day.
DURATION_MAX_S = 86400.0
#: Most events in one experiment.
EVENTS_MAX = 10_000
#: Most events at one tick: the live loop applies at most this many at one tick boundary (its
#: work there is bounded so that an e-stop is never held up; one change costs 25-160 us).
EVENTS_PER_TICK_MAX = 16
#: Longest name or notes (characters); a label is one line of at most
#: :data:`pam_control.runs.schema.LABEL_MAX_CHARS`, as ``POST /api/start``'s.
TEXT_MAX = 1000
#: Control characters a one-line label may not hold (``POST /api/start``'s rule).
_CONTROL = frozenset(map(chr, [*range(0x20), 0x7F]))


class ExperimentError(ValueError):
    """An experiment that cannot run; ``field`` is the path of the bad entry (``events[2].t``)."""

    def __init__(self, field: str, value: object, bound: str) -> None:
        self.field = field
        self.value = value
        self.bound = bound
        super().__init__(f"{field} must be {bound} (got {value!r})")


@dataclass(frozen=True)
class Event:
    """One scheduled change.

    Attributes
    ----------
    k : int
        Tick from the run's start at whose boundary it applies.
    kind : {"load", "controller", "reference", "estop"}
        What it changes.
    value : dict
        ``{"mass_kg": m}``, a controller patch, a reference body, or ``{}`` for an e-stop.
    """

    k: int
    kind: str
    value: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The event as given in a file, with its tick."""
        return {"k": self.k, self.kind: True if self.kind == "estop" else dict(self.value)}


def _printable(s: str) -> str:
    """``s`` with what cannot be UTF-8 (a lone surrogate) escaped: safe in a message."""
    return s.encode("utf-8", "backslashreplace").decode("utf-8")


def _check_unicode(body: Mapping[str, Any]) -> None:
    """Refuse a lone surrogate (``"\\ud800"`` in JSON) in any key or string of ``body``.

    Python reads one from JSON, but it is not text: the loop's event ring, the run database and
    the JSON replies would each fail to encode it, deep inside, with "'utf-8' codec can't
    encode". Iterative, so a deeply nested body cannot exhaust the stack.

    Raises
    ------
    ExperimentError
        Naming the entry (``label``, ``events[3].controller``; a key's surrogate escaped).
    """
    stack: list[tuple[str, object]] = [("", body)]
    while stack:
        path, v = stack.pop()
        if isinstance(v, str):
            if not _is_text(v):
                raise ExperimentError(path or "experiment", v, _TEXT_BOUND)
        elif isinstance(v, Mapping):
            for key, x in v.items():
                name = str(key)
                where = f"{path}.{_printable(name)}" if path else _printable(name)
                if not _is_text(name):
                    raise ExperimentError(where, name, _TEXT_BOUND + " (a key)")
                stack.append((where, x))
        elif isinstance(v, list | tuple):
            stack.extend((f"{path}[{i}]", x) for i, x in enumerate(v))


#: The bound a string with a lone surrogate breaks.
_TEXT_BOUND = "valid Unicode text (no lone surrogate such as \\ud800)"


def _is_text(s: str) -> bool:
    """True if ``s`` encodes as UTF-8 (no lone surrogate)."""
    if s.isascii():
        return True
    try:
        s.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _num(path: str, v: object, lo: float, hi: float) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ExperimentError(path, v, f"a number in [{lo:g}, {hi:g}]")
    if not lo <= v <= hi:
        raise ExperimentError(path, v, f"in [{lo:g}, {hi:g}]")
    return float(v)


def _reference(path: str, body: object) -> Reference:
    if not isinstance(body, Mapping):
        raise ExperimentError(path, body, "a table (kind, amplitude_deg, freq_hz, ...)")
    known = {f.name for f in dataclasses.fields(Reference) if f.init}
    for name in body:
        if name == "csv":
            raise ExperimentError(
                f"{path}.csv", body[name], "in an experiment file (over REST: table = [[t_s, deg]])"
            )
        if name not in known:
            raise ExperimentError(f"{path}.{name}", body[name], "a reference field")
    try:
        return Reference(**dict(body))
    except ReferenceError as exc:
        raise ExperimentError(f"{path}.{exc.field}", exc.value, exc.bound) from None


def _controller(
    path: str, body: object, presets_file: PresetsSource = None
) -> tuple[ConfigBase, str | None]:
    if not isinstance(body, Mapping):
        raise ExperimentError(path, body, "a table: {preset = NAME} or a controller body")
    try:
        if "preset" in body:
            if len(body) != 1:
                other = next(n for n in body if n != "preset")
                raise ExperimentError(f"{path}.{other}", body[other], "absent beside preset")
            name = str(body["preset"])
            if presets_file is None:
                return preset(name).config, name
            try:
                return resolve_preset(name, presets_file)[0], name
            except PresetsFileError as exc:
                raise ExperimentError(
                    f"{path}.preset", name, f"in a readable presets file ({exc})"
                ) from None
        return config_from_dict(body, whole=True), None
    except GainError as exc:
        raise ExperimentError(f"{path}.{exc.field}", exc.value, exc.bound) from None


def _inline_csv_tables(body: object, base: Path) -> Any:
    """A file's ``reference = {csv = "r.csv"}`` (and its events' references) as a ``table``
    reference with the CSV's points (:func:`pam_control.references.read_table_csv`; a relative
    path is from the experiment file's folder). Nothing else changes."""
    if not isinstance(body, Mapping):
        return body

    def inline(path: str, ref: object) -> object:
        if not isinstance(ref, Mapping) or "csv" not in ref:
            return ref
        out = {k: v for k, v in ref.items() if k != "csv"}
        src = ref["csv"]
        if not isinstance(src, str):
            raise ExperimentError(f"{path}.csv", src, "a CSV file's path")
        f = Path(src) if Path(src).is_absolute() else base / src
        try:
            out["table"] = [list(p) for p in read_table_csv(f)]
        except OSError as exc:
            raise ExperimentError(f"{path}.csv", src, f"a readable CSV file ({exc})") from None
        except ReferenceError as exc:
            raise ExperimentError(f"{path}.csv", exc.value, exc.bound) from None
        out.setdefault("kind", "table")
        return out

    new = dict(body)
    if "reference" in new:
        new["reference"] = inline("reference", new["reference"])
    evs = new.get("events")
    if isinstance(evs, list):
        new["events"] = [
            {**ev, "reference": inline(f"events[{i}].reference", ev["reference"])}
            if isinstance(ev, Mapping) and "reference" in ev
            else ev
            for i, ev in enumerate(evs)
        ]
    return new


@dataclass(frozen=True)
class Experiment:
    """A validated experiment (see the module docstring).

    Attributes
    ----------
    controller : ConfigBase
        The controller at the start.
    preset : str or None
        The preset it came from.
    reference : Reference
        The reference at the start, on the run's clock.
    duration_s : float
        Run length (s).
    events : tuple of Event
        Sorted by tick (stable: the file's order within a tick).
    plant : str or None
        The plant the file expects.
    start_ramp_s : float
        Ramp-in of the reference from the measured angle (s).
    reference_blend_s : float
        Blend time of a reference change (s).
    Ts : float
        Sample time (s).
    name, label : str or None
        What the experiment is called, and a free label stored with its run.
    source : dict
        The body it was made from.
    """

    controller: ConfigBase
    reference: Reference
    duration_s: float
    events: tuple[Event, ...] = ()
    preset: str | None = None
    plant: str | None = None
    start_ramp_s: float = 1.0
    reference_blend_s: float = 0.5
    Ts: float = 0.005
    name: str | None = None
    label: str | None = None
    source: dict[str, Any] = field(default_factory=dict, compare=False)

    @property
    def n_ticks(self) -> int:
        """Ticks in the run: ``round(duration_s / Ts)``."""
        return round(self.duration_s / self.Ts)

    @classmethod
    def from_dict(
        cls, body: Mapping[str, Any], Ts: float = 0.005, presets_file: PresetsSource = None
    ) -> Experiment:
        """Validate a body (a parsed TOML file or a JSON request).

        ``controller = {preset = NAME}`` names a built-in preset, or with ``presets_file`` also a
        user preset of that file, or of that mapping of presets already read (name ->
        configuration; nothing is read then: :func:`pam_control.userpresets.resolve_preset`).

        Raises
        ------
        ExperimentError
            Naming the entry (``events[1].load.mass_kg``) and its bound.
        """
        if not isinstance(body, Mapping):
            raise ExperimentError("experiment", body, "a table")
        _check_unicode(body)
        known = {
            "controller",
            "reference",
            "duration_s",
            "events",
            "plant",
            "start_ramp_s",
            "reference_blend_s",
            "label",
            "name",
            "notes",
        }
        for name in body:
            if name not in known:
                raise ExperimentError(name, body[name], "one of " + ", ".join(sorted(known)))
        for name in ("controller", "reference", "duration_s"):
            if name not in body:
                raise ExperimentError(name, None, "given")
        duration = _num("duration_s", body["duration_s"], Ts, DURATION_MAX_S)
        cfg, preset_name = _controller("controller", body["controller"], presets_file)
        ref = _reference("reference", body["reference"])
        ramp = _num("start_ramp_s", body.get("start_ramp_s", 1.0), 0.0, 60.0)
        blend = _num("reference_blend_s", body.get("reference_blend_s", 0.5), 0.0, 60.0)
        plant = body.get("plant")
        if plant is not None and not isinstance(plant, str):
            raise ExperimentError("plant", plant, "a plant name")
        texts: dict[str, str | None] = {}
        for name in ("name", "label", "notes"):
            v = body.get(name)
            if v is not None and (not isinstance(v, str) or len(v) > TEXT_MAX):
                raise ExperimentError(name, v, f"a string of at most {TEXT_MAX} characters")
            texts[name] = v
        label = texts["label"]
        if label is not None and (len(label) > LABEL_MAX_CHARS or not _CONTROL.isdisjoint(label)):
            raise ExperimentError(
                "label",
                label if len(label) <= LABEL_MAX_CHARS else label[: LABEL_MAX_CHARS - 3] + "...",
                f"one line of at most {LABEL_MAX_CHARS} characters (no control characters), "
                "as POST /api/start's label",
            )
        n = round(duration / Ts)
        raw = body.get("events", [])
        if not isinstance(raw, Sequence) or isinstance(raw, str | bytes):
            raise ExperimentError("events", raw, "a list of events")
        if len(raw) > EVENTS_MAX:
            raise ExperimentError("events", f"{len(raw)} events", f"at most {EVENTS_MAX}")
        events: list[Event] = []
        current = cfg
        for i, ev in enumerate(raw):
            events.append(_event(f"events[{i}]", ev, n, Ts))
        events.sort(key=lambda e: e.k)  # stable: file order within a tick
        if len(events) > EVENTS_PER_TICK_MAX:
            k_busy, n_busy = Counter(e.k for e in events).most_common(1)[0]
            if n_busy > EVENTS_PER_TICK_MAX:
                raise ExperimentError(
                    "events",
                    f"{n_busy} events at run tick {k_busy}",
                    f"at most {EVENTS_PER_TICK_MAX} at one tick (the loop applies at most "
                    f"{EVENTS_PER_TICK_MAX} changes at one tick boundary, so that nothing holds "
                    "up an e-stop; spread them over ticks)",
                )
        for i, ev in enumerate(events):  # controller patches must apply in sequence
            if ev.kind == "controller":
                try:
                    current = patch_config(current, ev.value)
                except GainError as exc:
                    raise ExperimentError(
                        f"events[{i}].controller.{exc.field}", exc.value, exc.bound
                    ) from None
        return cls(
            controller=cfg,
            reference=ref,
            duration_s=duration,
            events=tuple(events),
            preset=preset_name,
            plant=plant,
            start_ramp_s=ramp,
            reference_blend_s=blend,
            Ts=Ts,
            name=texts["name"],
            label=texts["label"],
            source=dict(body),
        )

    @classmethod
    def from_file(
        cls, path: str | Path, Ts: float = 0.005, presets_file: PresetsSource = None
    ) -> Experiment:
        """Read and validate an experiment file: JSON for a ``.json`` name, else TOML.

        Raises
        ------
        ExperimentError
            For a file that cannot be read or parsed (``field`` "file") or an entry out of
            bounds.
        """
        if str(path).lower().endswith(".json"):
            try:
                with open(path, "rb") as fh:
                    body = json.load(fh)
            except (OSError, ValueError) as exc:
                raise ExperimentError("file", str(path), f"a readable JSON file ({exc})") from None
            return cls.from_dict(_inline_csv_tables(body, Path(path).parent), Ts, presets_file)
        return cls.from_toml(path, Ts, presets_file)

    @classmethod
    def from_toml(
        cls, path: str | Path, Ts: float = 0.005, presets_file: PresetsSource = None
    ) -> Experiment:
        """Read and validate a TOML experiment file.

        Raises
        ------
        ExperimentError
            For a file that is not TOML (``field`` "file") or an entry out of bounds.
        """
        try:
            with open(path, "rb") as fh:
                body = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise ExperimentError("file", str(path), f"valid TOML ({exc})") from None
        except OSError as exc:
            raise ExperimentError("file", str(path), f"a readable file ({exc})") from None
        return cls.from_dict(_inline_csv_tables(body, Path(path).parent), Ts, presets_file)

    def to_dict(self) -> dict[str, Any]:
        """The experiment as a body (events with their ticks)."""
        return {
            "controller": self.controller.to_dict(),
            "preset": self.preset,
            "reference": self.reference.to_dict(),
            "duration_s": self.duration_s,
            "start_ramp_s": self.start_ramp_s,
            "reference_blend_s": self.reference_blend_s,
            "plant": self.plant,
            "name": self.name,
            "label": self.label,
            "events": [e.to_dict() for e in self.events],
        }


def _event(path: str, ev: object, n: int, Ts: float) -> Event:
    if not isinstance(ev, Mapping):
        raise ExperimentError(path, ev, "a table with t or k and one of " + ", ".join(EVENT_KINDS))
    when = [w for w in ("t", "k") if w in ev]
    if len(when) != 1:
        raise ExperimentError(path, dict(ev), "given exactly one of t (s) or k (ticks)")
    if when[0] == "t":
        t = _num(f"{path}.t", ev["t"], 0.0, (n - 1) * Ts)
        k = round(t / Ts)
    else:
        kv = ev["k"]
        if isinstance(kv, bool) or not isinstance(kv, int) or not 0 <= kv < n:
            raise ExperimentError(f"{path}.k", kv, f"an integer in [0, {n - 1}]")
        k = int(kv)
    what = [name for name in ev if name not in ("t", "k")]
    if len(what) != 1 or what[0] not in EVENT_KINDS:
        raise ExperimentError(path, what, "exactly one of " + ", ".join(EVENT_KINDS))
    kind = what[0]
    value = ev[kind]
    if kind == "estop":
        if value is not True:
            raise ExperimentError(f"{path}.estop", value, "true")
        return Event(k, "estop", {})
    if kind == "load":
        if not isinstance(value, Mapping) or set(value) != {"mass_kg"}:
            raise ExperimentError(f"{path}.load", value, "a table {mass_kg = M}")
        try:
            m = check_load(value["mass_kg"])
        except ValueError as exc:
            raise ExperimentError(f"{path}.load.mass_kg", value["mass_kg"], str(exc)) from None
        return Event(k, "load", {"mass_kg": m})
    if kind == "reference":
        ref = _reference(f"{path}.reference", value)
        return Event(k, "reference", ref.to_dict())
    if not isinstance(value, Mapping) or not value:
        raise ExperimentError(f"{path}.controller", value, "a table of controller fields")
    return Event(k, "controller", dict(value))


def run_offline(
    exp: Experiment, plant: Plant, policy: SafePolicy | None = None
) -> tuple[Trace, list[dict[str, Any]]]:
    """Run ``exp`` on a simulated ``plant`` through the live loop's tick function.

    Parameters
    ----------
    exp : Experiment
        The experiment.
    plant : Plant
        The rig, at rest (its load at the start is the plant's).
    policy : SafePolicy, optional
        Safe state after an e-stop event (default: hold).

    Returns
    -------
    (Trace, list of dict)
        The run (t from the run's start) and the events as applied, each with its ``k``.
    """
    policy = policy if policy is not None else SafePolicy(Ts=plant.Ts)
    Ts = plant.Ts
    cfg = exp.controller
    ctrl = make_controller(cfg)
    ref_now: Trajectory = exp.reference
    # The ramp starts where the joint is: the simulated plant's noise-free angle at rest.
    theta0 = plant.theta_true
    theta0 = theta0 if math.isfinite(theta0) else 0.0  # unknown (hardware): from 0 deg
    traj: Trajectory = (
        RampIn(exp.reference, theta0, exp.start_ramp_s) if exp.start_ramp_s > 0 else ref_now
    )
    pending = list(exp.events)
    applied: list[dict[str, Any]] = []
    safe = None
    u_mean = CommandMean(policy.hold_ticks)
    out: list[Sample] = []
    for k in range(exp.n_ticks):
        while pending and pending[0].k == k:
            ev = pending.pop(0)
            if ev.kind == "load":
                plant.set_load(ev.value["mass_kg"])
            elif ev.kind == "controller":
                cfg = patch_config(cfg, ev.value)
                ctrl = switch_controller(ctrl, cfg)
            elif ev.kind == "reference":
                new = Reference(**ev.value)
                traj = Blend(traj, new, k * Ts, exp.reference_blend_s)
            elif safe is None:  # estop
                safe = policy.enter("estop", u_mean.mean(), k)
            applied.append({"k": k, "t": k * Ts, "kind": ev.kind, **ev.value})
        if safe is not None:
            out.append(hold_tick(k, plant, traj, 0, safe.command(k)))
        else:
            out.append(tick(k, plant, ctrl, traj))
        u_mean.push(out[-1].u)
    trace = Trace.from_samples(out, Ts, {"experiment": exp.to_dict(), "plant": plant.name})
    return trace, applied
