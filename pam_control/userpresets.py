"""Reading the user presets file: named controller bodies saved beside the built-in presets.

The live server saves user presets (``POST /api/controller/presets``, ``pam-control presets
save``) in one small JSON file beside the run database (:func:`presets_path`: ``runs.db`` ->
``runs.presets.json``); :mod:`server.user_presets` writes it and reads it through this module,
and the offline commands (``simulate``, ``table3``, ``sweep``, ``robustness``, ``tune``,
``experiment``) resolve ``--preset NAME`` through :func:`resolve_preset`: a built-in preset
first, then the file's. So both sides read one format with one reader. This module only reads.

The file::

    {"format": "pam-control presets 1",
     "presets": [{"name": "...", "description": "...", "body": {"type": ...}, "saved_at": "..."}]}

A body is validated against today's bounds when read
(:func:`pam_control.controllers.config_from_dict`); one that no longer validates is listed with
its ``problem`` and cannot be used.

The file is read through :mod:`pam_control.safeio`: a regular file only (a FIFO or a device in
its place is refused at once, never waited on), at most :data:`MAX_FILE_BYTES` and
:data:`MAX_FILE_DEPTH` levels of nesting; anything else is a :class:`PresetsFileError` naming
the file and the bound. A caller that already holds the presets it needs (the loop process, to
which the web side sends the configuration it resolved) passes them as a mapping instead of a
path (:data:`PresetsSource`): nothing is read then.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .controllers import PRESETS, ConfigBase, GainError, config_from_dict
from .runs.data import resolve_db_path
from .safeio import MAX_BYTES, MAX_DEPTH, FileRefusedError, read_json

__all__ = [
    "FILE_FORMAT",
    "MAX_FILE_BYTES",
    "MAX_FILE_DEPTH",
    "PresetsFileError",
    "PresetsSource",
    "UserPreset",
    "default_presets_path",
    "preset_names",
    "presets_path",
    "read_entries",
    "read_user_presets",
    "resolve_preset",
    "validate_body",
]

#: The ``format`` the file carries (a later layout would change it).
FILE_FORMAT = "pam-control presets 1"
#: The largest presets file read (bytes; 100 presets take about 30 KB).
MAX_FILE_BYTES = MAX_BYTES
#: The deepest nesting read (the file nests 4 deep: the file, its list, an entry, a body).
MAX_FILE_DEPTH = MAX_DEPTH

#: Where user presets come from: the presets file, the presets already read (name ->
#: configuration: nothing is read), or None (built-in presets only).
PresetsSource = str | os.PathLike[str] | Mapping[str, ConfigBase] | None


class PresetsFileError(RuntimeError):
    """The presets file exists but cannot be read as one (it is left untouched)."""


def presets_path(db_path: str | os.PathLike[str]) -> Path:
    """The presets file beside the run database: ``<dir>/<db stem>.presets.json``."""
    p = Path(db_path).expanduser()
    return p.with_name(f"{p.stem}.presets.json")


def default_presets_path(env: Mapping[str, str] | None = None) -> Path:
    """The file a server with the default database uses: beside ``$PAM_DB`` or the default."""
    return presets_path(resolve_db_path(None, env))


@dataclass(frozen=True)
class UserPreset:
    """One saved preset.

    Attributes
    ----------
    name : str
        Its name.
    description : str
        What it is for (may be empty).
    body : dict
        The controller body as saved (``type`` and the kind's fields).
    saved_at : str
        When it was saved (ISO 8601, UTC).
    config : ConfigBase or None
        The body validated against today's bounds; None if it no longer validates.
    problem : str or None
        Why it does not validate (then it cannot be applied).
    """

    name: str
    description: str
    body: dict[str, Any]
    saved_at: str
    config: ConfigBase | None
    problem: str | None = None

    def view(self) -> dict[str, Any]:
        """The ``GET /api/controller/presets`` entry."""
        out: dict[str, Any] = {
            "name": self.name,
            "description": self.description,
            "body": self.config.to_dict() if self.config is not None else self.body,
            "builtin": False,
            "saved_at": self.saved_at,
        }
        if self.problem is not None:
            out["problem"] = self.problem
        return out


def validate_body(body: Mapping[str, Any]) -> tuple[ConfigBase | None, str | None]:
    """``(config, None)`` for a body that validates, else ``(None, why)``."""
    try:
        return config_from_dict(body, whole=True), None
    except GainError as exc:
        return None, f"{exc.field}: must be {exc.bound}"
    except (TypeError, ValueError) as exc:
        return None, str(exc)


def read_entries(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The file's entries as stored (each a dict with a string ``name``); [] without a file.

    Raises
    ------
    PresetsFileError
        The file exists but cannot be read, is not a regular file, is larger than
        :data:`MAX_FILE_BYTES` or nests deeper than :data:`MAX_FILE_DEPTH`, is not JSON, or is
        not a :data:`FILE_FORMAT` file.
    """
    p = Path(path)
    try:
        data, _st = read_json(
            p, max_bytes=MAX_FILE_BYTES, max_depth=MAX_FILE_DEPTH, what="presets file"
        )
    except FileNotFoundError:
        return []
    except FileRefusedError as exc:
        raise PresetsFileError(f"{exc}; it is left as it is: fix it or move it away") from None
    except OSError as exc:
        raise PresetsFileError(f"presets file {p} cannot be read: {exc}") from None
    except ValueError as exc:  # not JSON, or not UTF-8
        raise PresetsFileError(
            f"presets file {p} is not JSON ({exc}); it is left as it is: fix it or move it away"
        ) from None
    if (
        not isinstance(data, dict)
        or data.get("format") != FILE_FORMAT
        or not isinstance(data.get("presets"), list)
    ):
        raise PresetsFileError(
            f"presets file {p} is not a {FILE_FORMAT!r} file; it is left as it is"
        )
    return [e for e in data["presets"] if isinstance(e, dict) and isinstance(e.get("name"), str)]


def read_user_presets(path: str | os.PathLike[str]) -> list[UserPreset]:
    """Every user preset of the file, in the order saved, each validated.

    Raises
    ------
    PresetsFileError
        As :func:`read_entries`.
    """
    out = []
    for e in read_entries(path):
        raw = e.get("body")
        body: dict[str, Any] = raw if isinstance(raw, dict) else {}
        cfg, problem = validate_body(body)
        out.append(
            UserPreset(
                name=e["name"],
                description=str(e.get("description") or ""),
                body=dict(body),
                saved_at=str(e.get("saved_at") or ""),
                config=cfg,
                problem=problem,
            )
        )
    return out


def preset_names(path: str | os.PathLike[str] | None) -> list[str]:
    """The built-in presets' names, then the file's (none without a file)."""
    users = [] if path is None else [u.name for u in read_user_presets(path)]
    return [*PRESETS, *(n for n in users if n not in PRESETS)]


def resolve_preset(name: str, path: PresetsSource) -> tuple[ConfigBase, str]:
    """The configuration of preset ``name``: a built-in one, else the user preset of ``path``.

    Parameters
    ----------
    name : str
        The preset.
    path : path-like, mapping or None
        The user presets file (None: built-in presets only). A missing file holds none. A
        mapping (name -> configuration) holds user presets already read: no file is read.

    Returns
    -------
    (ConfigBase, str)
        The settings, and where they came from: ``"built-in"`` or ``"user"``.

    Raises
    ------
    GainError
        Naming ``preset``: no such preset (listing every name there is), or a user preset whose
        body no longer validates (with why).
    PresetsFileError
        The file exists but is not a presets file.
    """
    if name in PRESETS:
        return PRESETS[name].config, "built-in"
    if isinstance(path, Mapping):
        if name in path:
            return path[name], "user"
        names = [*PRESETS, *path]
        bound = f"one of {', '.join(map(repr, names))} (built-in and the user presets given)"
        raise GainError("preset", name, bound)
    users = [] if path is None else read_user_presets(path)
    found = next((u for u in users if u.name == name), None)
    if found is None:
        names = [*PRESETS, *(u.name for u in users)]
        where = f" and the user presets of {path}" if path is not None else ""
        raise GainError("preset", name, f"one of {', '.join(map(repr, names))} (built-in{where})")
    if found.config is None:
        raise GainError("preset", name, f"a user preset whose body validates ({found.problem})")
    return found.config, "user"
