"""Building the loop service from the settings: the initial controller, the paper-mode check.

Used by the app's lifespan (:mod:`server.api.app`, which re-exports these names) when the loop runs
in the server process, and by the loop process (:mod:`server.loop.process`) when it runs in its
own: one recipe for both.
"""

from __future__ import annotations

from pam_control.controllers import (
    TABLE2_GAINS,
    ConfigBase,
    ControllerConfig,
    config_from_dict,
    make_controller,
    preset,
)
from pam_control.loop import Guard
from pam_control.model import ArxModel
from pam_control.plants.base import Plant
from pam_control.references import Reference
from pam_control.runs.data import resolve_db_path
from pam_control.userpresets import presets_path
from server.loop.core import LoopService, paper_mode_message
from server.settings import Settings

__all__ = ["PaperStartError", "build_service", "check_initial_controller", "initial_controller"]


class PaperStartError(ValueError):
    """An initial controller in the paper's mode on a real rig without ``confirm_paper``."""


def initial_controller(settings: Settings) -> tuple[ConfigBase, str | None]:
    """The initial controller's configuration and the preset it comes from.

    The preset (``settings.preset``, ``hardware`` by default), unless one of ``controller``,
    ``mode``, ``boundary_layer_deg`` is given: then the paper's law with Table II's gains of
    ``controller`` (default ``asmc``) in ``mode`` (default ``safe``), with the boundary layer in
    safe mode, as before presets existed (no preset).
    """
    if settings.initial_controller is not None:  # from a rig profile (serve --profile)
        return config_from_dict(settings.initial_controller, whole=True), settings.profile
    if not settings.legacy_controller:
        p = preset(settings.preset)
        return p.config, p.name
    base = TABLE2_GAINS[settings.controller]
    bl = settings.boundary_layer_deg if settings.mode == "safe" else None
    config = ControllerConfig(
        kind=settings.controller,
        k_sw=base.k_sw,
        alpha=base.alpha,
        phi=base.phi,
        mode=settings.mode,
        boundary_layer=bl,
    )
    return config, None


def initial_model(settings: Settings) -> ArxModel | None:
    """The initial design model from a rig profile (``initial_model``), or None: the paper's."""
    m = settings.initial_model
    if m is None:
        return None
    return ArxModel(a=tuple(m["a"]), b=tuple(m["b"]), Ts=float(m["Ts"]))


def check_initial_controller(settings: Settings, plant: Plant) -> tuple[ConfigBase, str | None]:
    """:func:`initial_controller`, refused in the paper's mode on a real rig unless confirmed.

    Raises
    ------
    PaperStartError
        If the configuration is in the paper's mode, ``plant`` is not simulated and
        ``settings.confirm_paper`` is false; the message names ``--confirm-paper``.
    """
    config, preset_name = initial_controller(settings)
    simulated = bool(plant.simulated)
    if not simulated and getattr(config, "mode", None) == "paper" and not settings.confirm_paper:
        raise PaperStartError(
            paper_mode_message(plant.name, "--confirm-paper (PAM_CONFIRM_PAPER=true)")
        )
    return config, preset_name


def build_service(
    settings: Settings, plant: Plant, *, service_cls: type[LoopService] = LoopService
) -> LoopService:
    """The loop service for ``plant`` with the settings' initial controller, limits and safety.

    ``service_cls`` is the class to make (the loop process passes its subclass).

    Raises
    ------
    PaperStartError
        If the initial controller is in the paper's mode, the plant is not simulated and
        ``settings.confirm_paper`` is false.
    """
    config, preset_name = check_initial_controller(settings, plant)
    model = initial_model(settings)
    controller = make_controller(config) if model is None else make_controller(config, model)
    reference = Reference("pure_sine", amplitude_deg=20.0, freq_hz=0.1)
    guard = Guard(theta_limit_deg=settings.theta_limit_deg, u_raw_limit_v=settings.u_raw_limit_v)
    service = service_cls(
        plant,
        controller,
        reference,
        guard=guard,
        timing=settings.timing,
        timing_window_s=settings.timing_window_s,
        rt_priority=settings.rt_priority,
        preset=preset_name,
        estop_safe=settings.estop_safe,
        safe_ramp_s=settings.safe_ramp_s,
        start_ramp_s=settings.start_ramp_s,
        reference_blend_s=settings.reference_blend_s,
        model_source="paper" if model is None else f"profile {settings.profile}",
    )
    # an experiment's {"preset": NAME} may name a user preset: the file beside the run database
    service.presets_file = presets_path(resolve_db_path(settings.db))
    return service
