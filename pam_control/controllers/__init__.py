"""Control laws: a :class:`Controller` protocol, a registry of kinds, and the built-in presets.

Kinds (``type``): ``asmc`` and ``smc`` (the paper's law, eq. 10-12, paper and safe mode),
``asmc_hw`` (the ASMC for hardware) and ``pid2dof`` (the 2-DOF baseline). Presets: ``hardware``,
``baseline``, ``paper``, ``paper_smc``, ``safe``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..lazy import attach

if TYPE_CHECKING:
    from .base import ConfigBase, Controller, GainError, Param, RefWindow
    from .baseline import PidConfig, TwoDofPID
    from .design import B1_MIN, check_design_model, design_problems, pole_radius
    from .hardware import HardwareASMC, HardwareConfig
    from .registry import (
        KINDS,
        PRESETS,
        KindSpec,
        Preset,
        all_params,
        config_from_dict,
        describe_kinds,
        key_gains,
        kind_names,
        make_controller,
        patch_config,
        preset,
        spec,
        switch_controller,
    )
    from .smc import (
        TABLE2_GAINS,
        ControllerConfig,
        SlidingModeController,
        default_p_max,
    )

__all__ = [
    "B1_MIN",
    "KINDS",
    "PRESETS",
    "TABLE2_GAINS",
    "ConfigBase",
    "Controller",
    "ControllerConfig",
    "GainError",
    "HardwareASMC",
    "HardwareConfig",
    "KindSpec",
    "Param",
    "PidConfig",
    "Preset",
    "RefWindow",
    "SlidingModeController",
    "TwoDofPID",
    "all_params",
    "check_design_model",
    "config_from_dict",
    "default_p_max",
    "describe_kinds",
    "design_problems",
    "key_gains",
    "kind_names",
    "make_controller",
    "patch_config",
    "pole_radius",
    "preset",
    "spec",
    "switch_controller",
]

#: Each re-exported name and its submodule: imported on first use (:mod:`pam_control.lazy`).
_HOME: dict[str, str] = {
    "ConfigBase": "base",
    "Controller": "base",
    "GainError": "base",
    "Param": "base",
    "RefWindow": "base",
    "PidConfig": "baseline",
    "TwoDofPID": "baseline",
    "B1_MIN": "design",
    "check_design_model": "design",
    "design_problems": "design",
    "pole_radius": "design",
    "HardwareASMC": "hardware",
    "HardwareConfig": "hardware",
    "KINDS": "registry",
    "PRESETS": "registry",
    "KindSpec": "registry",
    "Preset": "registry",
    "all_params": "registry",
    "config_from_dict": "registry",
    "describe_kinds": "registry",
    "key_gains": "registry",
    "kind_names": "registry",
    "make_controller": "registry",
    "patch_config": "registry",
    "preset": "registry",
    "spec": "registry",
    "switch_controller": "registry",
    "TABLE2_GAINS": "smc",
    "ControllerConfig": "smc",
    "SlidingModeController": "smc",
    "default_p_max": "smc",
}

__getattr__, __dir__ = attach(__name__, _HOME, __all__)
