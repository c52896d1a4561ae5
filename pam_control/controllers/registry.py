"""The controller kinds by name, and the built-in presets.

A kind is a :class:`KindSpec`: its settings class (whose :class:`~.base.Param` fields are the one
source of truth for validation, REST schemas, CLI options and the dashboard form), its controller
factory, what its ``s`` and ``p_hat`` signals mean, and whether the vectorised batch runner
(:func:`pam_control.simulate.simulate_batch`) can run it. Adding a law is a new module plus one
entry in :data:`KINDS`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from .. import names
from ..model import PAPER_MODEL, ArxModel
from .base import ConfigBase, Controller, GainError, Param
from .baseline import PidConfig, TwoDofPID
from .hardware import HardwareASMC, HardwareConfig
from .smc import TABLE2_GAINS, ControllerConfig, SlidingModeController

__all__ = [
    "KINDS",
    "PRESETS",
    "KindSpec",
    "Preset",
    "all_params",
    "config_from_dict",
    "describe_kinds",
    "key_gains",
    "kind_names",
    "make_controller",
    "patch_config",
    "preset",
    "spec",
    "switch_controller",
]


@dataclass(frozen=True)
class KindSpec:
    """One controller kind.

    Attributes
    ----------
    kind : str
        The ``type`` value.
    title : str
        A short human name.
    config_cls : type
        Its settings dataclass (a :class:`~.base.ConfigBase`).
    factory : callable
        ``(config, model) -> Controller``.
    signals : mapping of str to str
        What the stream's ``s`` and ``p_hat`` carry for this kind (with units).
    batched : bool
        :func:`~pam_control.simulate.simulate_batch` runs it vectorised.
    key : tuple of str
        Its key gains: what a list of runs shows, beside the kind and the mode, to tell two
        runs of this kind apart; each must be one of its fields.
    """

    kind: str
    title: str
    config_cls: type[ConfigBase]
    factory: Callable[[Any, ArxModel], Controller]
    signals: Mapping[str, str]
    batched: bool
    key: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        names = {p.name for p in self.params}
        for name in self.key:
            if name not in names:
                raise ValueError(f"kind {self.kind!r}: key field {name!r} is not one of its fields")

    @property
    def params(self) -> tuple[Param, ...]:
        """The settings fields."""
        return self.config_cls.PARAMS

    def default_config(self) -> ConfigBase:
        """The kind's settings with every field at its default."""
        if self.config_cls is ControllerConfig:
            return TABLE2_GAINS[self.kind]
        return self.config_cls()


_SMC_SIGNALS = {
    "s": "sliding variable s_k = e_k + alpha e_{k-1} (deg), eq. (5)",
    "p_hat": "adaptive disturbance estimate p_hat_k (deg), eq. (12); 0 for SMC",
}

#: Every controller kind, by its ``type``.
KINDS: dict[str, KindSpec] = {
    "asmc": KindSpec(
        "asmc",
        "ASMC (paper, eq. 11-12)",
        ControllerConfig,
        SlidingModeController,
        _SMC_SIGNALS,
        batched=True,
        key=("k_sw", "alpha", "phi", "boundary_layer"),
    ),
    "smc": KindSpec(
        "smc",
        "SMC (paper, eq. 10)",
        ControllerConfig,
        SlidingModeController,
        _SMC_SIGNALS,
        batched=True,
        key=("k_sw", "alpha", "boundary_layer"),
    ),
    "asmc_hw": KindSpec(
        "asmc_hw",
        "ASMC for hardware (observer, predictor, smooth reaching law)",
        HardwareConfig,
        HardwareASMC,
        {
            "s": "sliding variable sigma = de/dt + lam e on the observer's state (deg/s)",
            "p_hat": "observer's disturbance estimate (b1 + b2) d_hat (deg)",
        },
        batched=False,
        key=("lam", "k_s", "eta", "boundary_layer"),
    ),
    "pid2dof": KindSpec(
        "pid2dof",
        "2-DOF baseline (feedforward + filtered PID)",
        PidConfig,
        TwoDofPID,
        {"s": "none (NaN)", "p_hat": "disturbance taken up by the integrator (deg)"},
        batched=False,
        key=("kp", "ki", "kd"),
    ),
}


def kind_names() -> tuple[str, ...]:
    """The controller kinds, in registry order."""
    return tuple(KINDS)


def spec(kind: object) -> KindSpec:
    """The :class:`KindSpec` of ``kind``.

    Raises
    ------
    GainError
        Naming ``type`` and the known kinds.
    """
    if not isinstance(kind, str) or kind not in KINDS:
        raise GainError("type", kind, "one of " + ", ".join(map(repr, KINDS)))
    return KINDS[kind]


def key_gains(controller: Mapping[str, Any] | None) -> dict[str, Any]:
    """The key fields (:attr:`KindSpec.key`) of a stored controller body, in the kind's order.

    Parameters
    ----------
    controller : mapping or None
        ``{"type": ..., fields...}`` as a run's settings store it.

    Returns
    -------
    dict
        ``{field: value}`` for the key fields the body has; empty for no body or an unknown
        kind (a database written by another version may hold one).

    Examples
    --------
    >>> key_gains({"type": "pid2dof", "kp": 0.05, "ki": 0.2, "kd": 0.001, "tau_d": 0.01})
    {'kp': 0.05, 'ki': 0.2, 'kd': 0.001}
    """
    if not isinstance(controller, Mapping):
        return {}
    s = KINDS.get(str(controller.get("type")))
    if s is None:
        return {}
    return {name: controller[name] for name in s.key if name in controller}


def all_params() -> dict[str, Param]:
    """Every settings field of every kind by name (the first kind's record where names repeat)."""
    out: dict[str, Param] = {}
    for s in KINDS.values():
        for p in s.params:
            out.setdefault(p.name, p)
    return out


def config_from_dict(body: Mapping[str, Any], *, whole: bool = False) -> ConfigBase:
    """Settings from a JSON body ``{"type": ..., fields...}``.

    Parameters
    ----------
    body : mapping
        Must have ``type``. Missing fields take the kind's defaults (Table II's gains for the
        paper's kinds) unless ``whole`` and the field is required.
    whole : bool
        A whole configuration (``PUT``): required fields must be present.

    Raises
    ------
    GainError
        For a missing ``type``, an unknown kind or field, or a value out of bounds.
    """
    if "type" not in body:
        raise GainError("type", None, "one of " + ", ".join(map(repr, KINDS)))
    s = spec(body["type"])
    fields = {p.name for p in s.params}
    for name, value in body.items():
        if name != "type" and name not in fields:
            raise GainError(
                name, value, f"a field of type {s.kind!r} ({', '.join(sorted(fields))})"
            )
    if whole:
        for p in s.params:
            if p.required and p.name not in body:
                raise GainError(p.name, None, f"given ({p.bound()})")
    base = s.default_config()
    return base.with_changes(**dict(body))


def patch_config(current: ConfigBase, changes: Mapping[str, Any]) -> ConfigBase:
    """``current`` with ``changes``; a new ``type`` of another family starts from its defaults.

    Raises
    ------
    GainError
        For an unknown kind or field, or a value out of bounds.
    """
    ch = dict(changes)
    new_kind = ch.pop("type", current.kind)
    s = spec(new_kind)
    if isinstance(current, s.config_cls):
        return current.with_changes(type=new_kind, **ch)
    return config_from_dict({"type": new_kind, **ch})


def make_controller(config: ConfigBase, model: ArxModel = PAPER_MODEL) -> Controller:
    """A controller of ``config``'s kind on the design ``model``."""
    return spec(config.kind).factory(config, model)


def switch_controller(current: Controller, config: ConfigBase) -> Controller:
    """Apply ``config`` to ``current`` if it is of the same law (bumpless), else a new controller.

    A new law starts from the command ``current`` last applied (its ``reset(u_prev)``), on the
    same design model.
    """
    s = spec(config.kind)
    if isinstance(current.config, s.config_cls):
        current.configure(config)
        return current
    new = s.factory(config, current.model)
    new.reset(u_prev=current.u)
    return new


@dataclass(frozen=True)
class Preset:
    """A named controller body.

    Attributes
    ----------
    name : str
        Preset name.
    description : str
        What it is for.
    config : ConfigBase
        The settings.
    """

    name: str
    description: str
    config: ConfigBase

    def body(self) -> dict[str, object]:
        """The body ``PUT /api/controller`` accepts unchanged."""
        return self.config.to_dict()


#: The built-in presets.
PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset(
            "hardware",
            "recommended for a real rig: ASMC with observer, 20 ms dead-time predictor, smooth "
            "reaching law, 20 V/s slew limit",
            HardwareConfig(),
        ),
        Preset(
            "baseline",
            "2-DOF baseline: model feedforward + filtered PID with anti-windup",
            PidConfig(),
        ),
        Preset(
            "paper",
            "the paper's ASMC, Table II as printed (K_sw 0.5, alpha 0.1, phi 0.04), paper mode: "
            "winds up under saturation",
            TABLE2_GAINS["asmc"],
        ),
        Preset(
            "paper_smc", "the paper's SMC, Table II (K_sw 0.75, alpha 0.1)", TABLE2_GAINS["smc"]
        ),
        Preset(
            "safe",
            "the paper's ASMC in safe mode with a 0.5 deg boundary layer (anti-windup, projection)",
            ControllerConfig(kind="asmc", mode="safe", boundary_layer=0.5),
        ),
    )
}
if tuple(PRESETS) != names.PRESET_NAMES:  # the list the command line offers without this import
    raise RuntimeError(f"PRESETS {tuple(PRESETS)} differ from names.PRESET_NAMES")


def preset(name: str) -> Preset:
    """A built-in preset by name.

    Raises
    ------
    GainError
        Naming ``preset`` and the known names.
    """
    if name not in PRESETS:
        raise GainError("preset", name, "one of " + ", ".join(map(repr, PRESETS)))
    return PRESETS[name]


def describe_kinds() -> list[dict[str, Any]]:
    """Every kind for forms: ``type``, ``title``, ``fields``, ``signals``, ``batched``, defaults."""
    return [
        {
            "type": s.kind,
            "title": s.title,
            "fields": [p.describe() for p in s.params],
            "defaults": s.default_config().to_dict(),
            "signals": dict(s.signals),
            "batched": s.batched,
        }
        for s in KINDS.values()
    ]
