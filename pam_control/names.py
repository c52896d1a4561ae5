"""The names a command line offers before anything heavy is imported.

``pam-control --help`` and the commands' parsers (here and those the ``pam_control.commands``
entry points register, such as ``serve``) list these as choices; importing this module imports
nothing, so the parser is built without numpy. Each list is written here once: the modules
that own the things named use these tuples (:data:`pam_control.plants.registry.PLANTS`,
:data:`pam_control.loop.SAFE_MODES`, :data:`pam_control.runs.export.FORMATS`), and the built-in
presets (:data:`pam_control.controllers.PRESETS`) are checked against :data:`PRESET_NAMES`
when the registry is imported.
"""

from __future__ import annotations

__all__ = ["EXPORT_FORMATS", "PLANTS", "PRESET_NAMES", "SAFE_MODES"]

#: Names of the simulated plants, in the order the commands list them.
PLANTS: tuple[str, ...] = ("arx", "twin", "twin-itv")

#: The safe states of a loop that no law drives: keep the last command, ramp to P0, vent to P0.
SAFE_MODES: tuple[str, ...] = ("hold", "ramp", "vent")

#: The file formats of an exported run.
EXPORT_FORMATS: tuple[str, ...] = ("csv", "parquet", "mat", "mcap")

#: The built-in controller presets, in the registry's order.
PRESET_NAMES: tuple[str, ...] = ("hardware", "baseline", "paper", "paper_smc", "safe")
