"""Rig profiles: what commissioning learned about a rig, so the next day starts from it.

``pam-control commission`` ends, when the rig is ready, by saving a **profile** under a name
(``--profile``, default ``rig``): the sign setting (``invert_theta``), the window it kept the
joint in, the measured dead time, the identified model (the controller's design model), and the
designed controller -- also saved as a user preset of the same name, so the dashboard's preset
list offers it. ``pam-control serve --profile NAME`` loads it: the sign setting, the model and
the controller become the server's initial ones.

The profiles live beside the run database (as the user presets do):
``<dir>/<db stem>.profiles.json``, ``{"format": "pam-control rig profiles 1", "profiles":
[...]}``, written atomically (a reader sees the old file or the new one), read through
:func:`pam_control.safeio.read_json` (a regular file, bounded in size and nesting).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pam_control.controllers import ConfigBase, config_from_dict
from pam_control.model import ArxModel
from pam_control.safeio import FileRefusedError, read_json
from server.user_presets import atomic_write_text, check_name

__all__ = [
    "FILE_FORMAT",
    "ProfileError",
    "RigProfile",
    "load_profile",
    "profiles_path",
    "read_profiles",
    "save_profile",
]

FILE_FORMAT = "pam-control rig profiles 1"
#: Profiles a file holds at most (a lab's rigs and their variants, not a history).
MAX_PROFILES = 64


class ProfileError(ValueError):
    """A profile that is missing or does not hold together; the message names the field."""


def profiles_path(db_path: str | os.PathLike[str]) -> Path:
    """The profiles file beside the run database: ``<dir>/<db stem>.profiles.json``."""
    p = Path(db_path).expanduser()
    return p.with_name(f"{p.stem}.profiles.json")


@dataclass(frozen=True)
class RigProfile:
    """One rig's commissioned settings.

    Attributes
    ----------
    name : str
        The profile's name (a preset name: letters, digits, ``-_.``).
    invert_theta : bool
        The sign setting: the measured angle negated.
    dead_time_ms : float
        The measured dead time (ms).
    model : dict
        The design model ``{"a", "b", "Ts"}`` (and the identification's figures: ``K``,
        ``wn``, ``zeta``, ``nk``).
    controller : dict
        The designed controller, a body ``PUT /api/controller`` accepts.
    window : dict
        The window commissioning kept the joint in (``center_deg``, ``half_width_deg``, ...).
    created_at : str
        When it was saved (ISO 8601, UTC).
    """

    name: str
    invert_theta: bool
    dead_time_ms: float
    model: dict[str, Any]
    controller: dict[str, Any]
    window: dict[str, Any] = field(default_factory=dict)
    created_at: str = ""

    def arx(self) -> ArxModel:
        """The design model."""
        return ArxModel(
            a=tuple(self.model["a"]), b=tuple(self.model["b"]), Ts=float(self.model["Ts"])
        )

    def config(self) -> ConfigBase:
        """The designed controller's configuration."""
        return config_from_dict(self.controller, whole=True)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form (the file's entries)."""
        return asdict(self)


def _check(d: Mapping[str, Any]) -> RigProfile:
    """A :class:`RigProfile` from its JSON form, or :class:`ProfileError` naming the field."""
    if not isinstance(d, Mapping):
        raise ProfileError("a profile must be a JSON object")
    try:
        name = check_name(d.get("name"))
    except ValueError as exc:
        raise ProfileError(f"name: {exc}") from None
    inv = d.get("invert_theta")
    if not isinstance(inv, bool):
        raise ProfileError(f"profile {name!r}: invert_theta must be true or false")
    dt = d.get("dead_time_ms")
    if isinstance(dt, bool) or not isinstance(dt, int | float) or not 0 <= dt <= 1000:
        raise ProfileError(f"profile {name!r}: dead_time_ms must be a number in [0, 1000] ms")
    model = d.get("model")
    ctrl = d.get("controller")
    if not isinstance(model, Mapping) or not isinstance(ctrl, Mapping):
        raise ProfileError(f"profile {name!r}: model and controller must be JSON objects")
    window = d.get("window") or {}
    if not isinstance(window, Mapping):
        raise ProfileError(f"profile {name!r}: window must be a JSON object")
    prof = RigProfile(
        name=name,
        invert_theta=inv,
        dead_time_ms=float(dt),
        model=dict(model),
        controller=dict(ctrl),
        window=dict(window),
        created_at=str(d.get("created_at") or ""),
    )
    try:
        m = prof.arx()
    except (KeyError, TypeError, ValueError) as exc:
        raise ProfileError(f"profile {name!r}: model: {exc}") from None
    if not math.isclose(m.Ts, 0.005, rel_tol=1e-9):
        raise ProfileError(f"profile {name!r}: model.Ts must be the loop's 0.005 s (got {m.Ts})")
    try:
        prof.config()
    except (KeyError, TypeError, ValueError) as exc:
        raise ProfileError(f"profile {name!r}: controller: {exc}") from None
    return prof


def read_profiles(path: str | os.PathLike[str]) -> list[RigProfile]:
    """Every profile of the file (none when it does not exist).

    Raises
    ------
    ProfileError
        An unreadable file (not a regular file, too large, not JSON, another format) or an
        entry that does not hold together.
    """
    p = Path(path)
    if not p.exists():
        return []
    try:
        data, _ = read_json(p, what="profiles file")
    except (FileRefusedError, OSError, ValueError) as exc:
        raise ProfileError(f"{p}: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != FILE_FORMAT:
        raise ProfileError(f"{p}: not a profiles file (format {FILE_FORMAT!r})")
    entries = data.get("profiles")
    if not isinstance(entries, list):
        raise ProfileError(f"{p}: profiles must be a list")
    return [_check(e) for e in entries]


def load_profile(path: str | os.PathLike[str], name: str) -> RigProfile:
    """The profile ``name`` of the file; :class:`ProfileError` naming the ones there."""
    profiles = read_profiles(path)
    for prof in profiles:
        if prof.name == name:
            return prof
    have = ", ".join(repr(p.name) for p in profiles) or "none"
    raise ProfileError(
        f"no profile {name!r} in {path} (profiles there: {have}); pam-control commission "
        "saves one when a rig is ready"
    )


def save_profile(path: str | os.PathLike[str], profile: Mapping[str, Any]) -> RigProfile:
    """Save ``profile`` (its JSON form), replacing one of the same name; the saved profile."""
    prof = _check(profile)
    p = Path(path)
    kept = [x for x in read_profiles(p) if x.name != prof.name]
    if len(kept) >= MAX_PROFILES:
        raise ProfileError(f"{p}: {MAX_PROFILES} profiles at most; delete one first")
    entries = [x.to_dict() for x in kept] + [prof.to_dict()]
    text = json.dumps({"format": FILE_FORMAT, "profiles": entries}, indent=2) + "\n"
    atomic_write_text(p, text)
    return prof
