"""User-defined controller presets: named controller bodies saved beside the built-in ones.

A user preset is a name, a description and a whole controller body (any kind of
:data:`pam_control.controllers.KINDS`, validated by :func:`pam_control.controllers.config_from_dict`
when it is saved and again when it is read back). They live in one small JSON file next to the
run database (:func:`presets_path`: ``runs.db`` -> ``runs.presets.json``), owned by the web
process (which writes it here and reads it through :mod:`pam_control.userpresets`, the reader
the offline commands' ``--preset`` uses too): the loop never reads or writes it, it only
receives the configuration a preset names, exactly as for a built-in preset (an experiment's
``{"preset": NAME}`` is resolved by the web side, which sends the loop the configuration).

The routes read and write it off the event loop (:meth:`UserPresets.read_all_async`,
:meth:`UserPresets.save_async`, :meth:`UserPresets.delete_async`, on the file-reading threads of
:func:`pam_control.safeio.read_off_loop`, with a timeout), and only a regular file of at most
:data:`~pam_control.userpresets.MAX_FILE_BYTES` nesting at most
:data:`~pam_control.userpresets.MAX_FILE_DEPTH` deep is read: a FIFO, a device, a huge or a
deeply nested file in its place is a :class:`PresetsFileError` naming the file and the bound
(the routes' 503, or the list's ``problem``), never a hang of the server.

Why a file and not a table of the run database: the run database has one writer, the loop
process's recorder (``server/runs/storage.py``), and a second writer in the web process would
contend
with its 25 ms commits; forwarding preset writes to the recorder would make the loop process own
them. The file is also there with ``--no-record``, is read by nobody else, and is small (at most
:data:`MAX_PRESETS` entries). Every write goes to a temporary file in the same directory, is
flushed to disk and renamed over the old one (``os.replace``), so a crash leaves either the old
file or the new one, never half of one. A file that cannot be read (not JSON, another format) is
reported and never overwritten: saving answers 503 until it is fixed or moved away.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import re
import tempfile
import threading
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pam_control.controllers import PRESETS, ConfigBase, GainError
from pam_control.safeio import READ_TIMEOUT_S, FileRefusedError, read_off_loop
from pam_control.userpresets import (
    FILE_FORMAT,
    PresetsFileError,
    UserPreset,
    presets_path,
    read_entries,
    read_user_presets,
)

__all__ = [
    "DESCRIPTION_MAX_CHARS",
    "FILE_FORMAT",
    "MAX_PRESETS",
    "NAME_MAX_CHARS",
    "NAME_PATTERN",
    "PresetsFileError",
    "UserPreset",
    "UserPresets",
    "check_name",
    "presets_path",
]

#: A preset name: a letter or digit, then letters, digits, ``_``, ``-`` or ``.``.
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]*$"
NAME_MAX_CHARS = 40
DESCRIPTION_MAX_CHARS = 200
#: The most user presets one file holds.
MAX_PRESETS = 100
_NAME_RE = re.compile(NAME_PATTERN)


def check_name(name: object) -> str:
    """``name`` if it is a valid user preset name.

    Raises
    ------
    GainError
        Naming ``name``: not a string, empty, longer than :data:`NAME_MAX_CHARS`, or not of
        :data:`NAME_PATTERN`.
    """
    bound = f"1-{NAME_MAX_CHARS} characters: a letter or digit, then letters, digits, '_', '-', '.'"
    if not isinstance(name, str) or not name or len(name) > NAME_MAX_CHARS:
        raise GainError("name", name, bound)
    if not _NAME_RE.match(name):
        raise GainError("name", name, bound)
    return name


def builtin_clash(name: str) -> str | None:
    """The built-in preset ``name`` would shadow (compared without case), or None."""
    low = name.lower()
    return next((b for b in PRESETS if b.lower() == low), None)


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so a reader sees the old file or the new one, never half.

    A temporary file in the same folder, flushed and synced, renamed over ``path``; then the
    folder synced, so the rename itself reaches the disk.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    with contextlib.suppress(OSError):
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


class UserPresets:
    """The user presets of one file (read on every call: the file is small and may be edited).

    Parameters
    ----------
    path : Path
        The JSON file (created, with its directory, on the first save).
    timeout_s : float
        How long the ``async`` methods wait for the file (s).
    """

    def __init__(self, path: str | os.PathLike[str], timeout_s: float = READ_TIMEOUT_S) -> None:
        self.path = Path(path)
        self.timeout_s = timeout_s
        self._lock = threading.Lock()
        self._cache: tuple[tuple[int, ...], tuple[UserPreset, ...]] | None = None

    # -- reading ---------------------------------------------------------------------------------
    def _read_raw(self) -> list[dict[str, Any]]:
        return read_entries(self.path)

    def read_all(self) -> list[UserPreset]:
        """Every user preset, in the order saved (``pam_control.userpresets.read_user_presets``).

        The last list read is kept with the file's identity (device, inode, size, modification
        time in ns) and given again while a ``stat`` finds the same: reading and validating 100
        presets cost 7-17 ms here, the cached list 0.06 ms. A save replaces the file (a new
        inode).

        Raises
        ------
        PresetsFileError
            The file exists but is not a presets file.
        """
        try:
            st = os.stat(self.path)
            key: tuple[int, ...] | None = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
        except OSError:
            key = None  # absent or unreadable: read_user_presets says which
        cached = self._cache
        if key is not None and cached is not None and cached[0] == key:
            return list(cached[1])
        users = read_user_presets(self.path)
        # Keyed by the stat before the read: a file replaced in between is read again next time.
        self._cache = None if key is None else (key, tuple(users))
        return users

    def get(self, name: str) -> UserPreset | None:
        """The preset called ``name`` (exactly), or None."""
        return next((p for p in self.read_all() if p.name == name), None)

    async def _off_loop(self, fn: Any, *args: Any, doing: str = "read", **kw: Any) -> Any:
        try:
            return await read_off_loop(
                functools.partial(fn, *args, **kw),
                path=self.path,
                what="presets file",
                timeout_s=self.timeout_s,
                doing=doing,
            )
        except FileRefusedError as exc:  # the timeout: the routes' PresetsFileError, a 503
            raise PresetsFileError(str(exc)) from None

    async def read_all_async(self) -> list[UserPreset]:
        """:meth:`read_all` on a file-reading thread: the event loop never waits on the file.

        Raises
        ------
        PresetsFileError
            As :meth:`read_all`, or the file was not read within :attr:`timeout_s`.
        """
        result: list[UserPreset] = await self._off_loop(self.read_all)
        return result

    async def save_async(
        self, name: str, config: ConfigBase, description: str = "", *, overwrite: bool = False
    ) -> UserPreset:
        """:meth:`save` on a file-reading thread (the same errors, and PresetsFileError for a
        save that did not end within :attr:`timeout_s`: it may still end)."""
        saved: UserPreset = await self._off_loop(
            self.save, name, config, description, overwrite=overwrite, doing="written"
        )
        return saved

    async def delete_async(self, name: str) -> bool:
        """:meth:`delete` on a file-reading thread (as :meth:`save_async`)."""
        found: bool = await self._off_loop(self.delete, name, doing="written")
        return found

    # -- writing ---------------------------------------------------------------------------------
    def _write(self, entries: list[dict[str, Any]]) -> None:
        text = json.dumps({"format": FILE_FORMAT, "presets": entries}, indent=2) + "\n"
        atomic_write_text(self.path, text)

    def save(
        self, name: str, config: ConfigBase, description: str = "", *, overwrite: bool = False
    ) -> UserPreset:
        """Save ``config`` as ``name``.

        Raises
        ------
        GainError
            A bad name (see :func:`check_name`).
        FileExistsError
            ``name`` is a built-in preset's (compared without case), or a user preset's and
            not ``overwrite``; or the file holds :data:`MAX_PRESETS` already.
        PresetsFileError
            The file exists but cannot be read (it is not overwritten).
        """
        check_name(name)
        clash = builtin_clash(name)
        if clash is not None:
            raise FileExistsError(
                f"preset {name!r} would shadow the built-in preset {clash!r}; choose another name"
            )
        with self._lock:
            entries = self._read_raw()
            at = next((i for i, e in enumerate(entries) if e["name"] == name), None)
            if at is not None and not overwrite:
                raise FileExistsError(
                    f"preset {name!r} exists already; give overwrite: true to replace it"
                )
            if at is None and len(entries) >= MAX_PRESETS:
                raise FileExistsError(
                    f"{MAX_PRESETS} user presets are saved already (the most); delete one first"
                )
            saved_at = datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")
            entry = {
                "name": name,
                "description": description,
                "body": config.to_dict(),
                "saved_at": saved_at,
            }
            if at is None:
                entries.append(entry)
            else:
                entries[at] = entry
            self._write(entries)
        return UserPreset(name, description, entry["body"], saved_at, config)  # type: ignore[arg-type]

    def delete(self, name: str) -> bool:
        """Delete ``name``; False if there is no such user preset.

        Raises
        ------
        PresetsFileError
            The file exists but cannot be read (it is not touched).
        """
        with self._lock:
            entries = self._read_raw()
            keep = [e for e in entries if e["name"] != name]
            if len(keep) == len(entries):
                return False
            self._write(keep)
        return True
