"""Dashboard layouts saved on the server: named chart arrangements a lab shares.

A layout is data (``{name, window_s, charts: [{signals, y}], readouts}``, validated by
:class:`server.api.schemas.LayoutIn` before it gets here). They live in one small JSON file beside
the run database (:func:`layouts_path`: ``runs.db`` -> ``runs.layouts.json``), owned by the web
process; the loop never sees them. Like the user presets (:mod:`server.user_presets`, whose
reasons apply: the run database has one writer, the loop process's recorder), every write goes to
a temporary file in the same folder and is renamed over the old one, so a crash leaves the old
file or the new one; reads are bounded (a regular file of at most 1 MiB, nesting bounded) and run
off the event loop with a timeout. A file that is not a layouts file is reported (a 503 naming
it) and never overwritten.
"""

from __future__ import annotations

import os
import threading
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pam_control.safeio import FileRefusedError, read_json, read_off_loop
from server.user_presets import atomic_write_text

__all__ = [
    "FILE_FORMAT",
    "MAX_LAYOUTS",
    "LayoutsFileError",
    "UserLayouts",
    "layouts_path",
]

#: The file's ``format`` field.
FILE_FORMAT = "pam-control layouts 1"
#: Most layouts one server keeps.
MAX_LAYOUTS = 100


class LayoutsFileError(OSError):
    """The layouts file exists but cannot be read as one (it is then never overwritten)."""


def layouts_path(db_path: str | os.PathLike[str]) -> Path:
    """The layouts file beside the run database: ``<dir>/<db stem>.layouts.json``."""
    p = Path(db_path).expanduser()
    return p.with_name(f"{p.stem}.layouts.json")


class UserLayouts:
    """The layouts file: read, save and delete named layouts (thread-safe, atomic writes).

    Parameters
    ----------
    path : Path
        The file (:func:`layouts_path`); made on the first save.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()

    def _read(self) -> list[dict[str, Any]]:
        try:
            data, _st = read_json(self.path, what="layouts file")
        except FileNotFoundError:
            return []
        except (FileRefusedError, ValueError, OSError) as exc:
            raise LayoutsFileError(f"{self.path}: not a layouts file ({exc})") from None
        if not isinstance(data, dict) or data.get("format") != FILE_FORMAT:
            raise LayoutsFileError(
                f"{self.path}: not a layouts file (no format {FILE_FORMAT!r}); "
                "move it away to save layouts"
            )
        entries = data.get("layouts")
        if not isinstance(entries, list) or not all(
            isinstance(e, dict) and isinstance(e.get("name"), str) for e in entries
        ):
            raise LayoutsFileError(f"{self.path}: 'layouts' is not a list of named layouts")
        return entries

    def read_all(self) -> list[dict[str, Any]]:
        """Every saved layout, in the order first saved (each with ``saved_at``, ISO 8601 UTC).

        Raises
        ------
        LayoutsFileError
            The file exists but is not a layouts file.
        """
        with self._lock:
            return self._read()

    def get(self, name: str) -> dict[str, Any] | None:
        """The layout ``name`` (exact, case-sensitive), or None."""
        return next((e for e in self.read_all() if e["name"] == name), None)

    def save(self, layout: dict[str, Any]) -> tuple[dict[str, Any], bool]:
        """Save ``layout`` (a validated layout's dict, with ``name``), replacing one of that name.

        Returns
        -------
        tuple
            ``(stored, created)``: the entry as stored (with ``saved_at``) and whether it is new.

        Raises
        ------
        FileExistsError
            :data:`MAX_LAYOUTS` are saved already and ``name`` is not one of them.
        LayoutsFileError
            The file exists but is not a layouts file (it is not overwritten).
        """
        stored = {**layout, "saved_at": datetime.now(UTC).isoformat(timespec="seconds")}
        with self._lock:
            entries = self._read()
            at = next((i for i, e in enumerate(entries) if e["name"] == layout["name"]), None)
            if at is None:
                if len(entries) >= MAX_LAYOUTS:
                    raise FileExistsError(
                        f"{MAX_LAYOUTS} layouts are saved already (the most); delete one first"
                    )
                entries.append(stored)
            else:
                entries[at] = stored
            self._write(entries)
        return stored, at is None

    def delete(self, name: str) -> bool:
        """Delete the layout ``name``; False when there is none."""
        with self._lock:
            entries = self._read()
            keep = [e for e in entries if e["name"] != name]
            if len(keep) == len(entries):
                return False
            self._write(keep)
        return True

    def _write(self, entries: list[dict[str, Any]]) -> None:
        import json

        text = json.dumps({"format": FILE_FORMAT, "layouts": entries}, indent=2) + "\n"
        atomic_write_text(self.path, text)

    async def read_all_async(self) -> list[dict[str, Any]]:
        """:meth:`read_all` on a file-reading thread, with a timeout (the event loop goes on)."""
        return await read_off_loop(self.read_all, path=self.path, what="layouts file")

    async def save_async(self, layout: dict[str, Any]) -> tuple[dict[str, Any], bool]:
        """:meth:`save` off the event loop."""
        return await read_off_loop(
            self.save, layout, path=self.path, what="layouts file", doing="written"
        )

    async def delete_async(self, name: str) -> bool:
        """:meth:`delete` off the event loop."""
        return await read_off_loop(
            self.delete, name, path=self.path, what="layouts file", doing="written"
        )
