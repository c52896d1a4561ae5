"""``serve --archive DIR|URL``: every ended run written to the lab archive, from the web process.

A daemon thread reads the run database (read-only, as every reader does) every ``interval_s``
and archives the runs that ended since it last looked
(:func:`pam_control.runs.archive.archive_runs`:
Parquet by rig and day, in a folder or on an object store through fsspec, each file whole or not
at all). It never touches the recorder or the loop: archiving a long run takes its time in this
thread. A failure (a full folder, an unreachable store) is logged, and the look is tried again
after a back-off that doubles from ``interval_s`` up to ``max_backoff_s``; the runs stay in the
database meanwhile, so nothing recorded is lost. A run already in the archive (its row file is
there: one listing per day folder of the runs to do, not a request per run) is not written
again, so a restart does not redo the archive.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

__all__ = ["Archiver"]

log = logging.getLogger("pam_control.server.archiver")


class Archiver:
    """The archiving thread of ``serve --archive``.

    Parameters
    ----------
    db_path : Path
        The run database.
    dest : str or Path
        The archive's folder or URL.
    rig : str
        This rig's name.
    interval_s : float
        Seconds between looks at the database.
    options : dict, optional
        The URL's fsspec options (``--archive-option``).
    max_backoff_s : float
        The longest wait after failed looks, s.
    """

    def __init__(
        self,
        db_path: Path,
        dest: str | Path,
        rig: str,
        interval_s: float = 2.0,
        options: dict[str, Any] | None = None,
        max_backoff_s: float = 30.0,
    ) -> None:
        from pam_control.runs.archive import check_rig, open_archive

        self.db_path = Path(db_path)
        self.dest = str(dest)
        self.options = dict(options or {})
        self.fs, self.root = open_archive(self.dest, self.options)
        self.rig = check_rig(rig)
        self.interval_s = float(interval_s)
        self.max_backoff_s = max(float(max_backoff_s), self.interval_s)
        self.archived: set[int] = set()
        self.errors = 0
        self.failing = 0  # looks failed in a row (0: the last look worked)
        self.last_error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pam-archiver", daemon=True)

    def state(self) -> dict[str, Any]:
        """What ``GET /api/status`` shows as ``archive`` (the URL without any user part)."""
        import re

        return {
            "dest": re.sub(r"://[^/@]*@", "://", self.dest),
            "rig": self.rig,
            "archived": len(self.archived),
            "errors": self.errors,
            "failing": self.failing,
            "last_error": self.last_error,
            "next_look_s": self.wait_s(),
        }

    def start(self) -> Archiver:
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 10.0) -> None:
        """Look once more (a run ended by shutdown is archived), then end the thread."""
        self._stop.set()
        self._thread.join(timeout_s)

    def wait_s(self) -> float:
        """Seconds to the next look: ``interval_s``, doubled per failed look up to the cap."""
        return min(self.interval_s * 2.0 ** min(self.failing, 16), self.max_backoff_s)

    def _run(self) -> None:
        while True:
            stopping = self._stop.wait(self.wait_s())
            try:
                self.archive_new()
            except Exception as exc:  # tried again at the next look
                self.errors += 1
                self.failing += 1
                self.last_error = f"{type(exc).__name__}: {(str(exc).splitlines() or [''])[0]}"
                log.warning(
                    "archive %s: %s (runs kept in the database; next look in %.0f s)",
                    self.dest,
                    self.last_error,
                    self.wait_s(),
                )
            else:
                if self.failing:
                    log.warning("archive %s: writable again", self.dest)
                self.failing = 0
                self.last_error = None
            if stopping:
                return

    def archive_new(self) -> int:
        """Archive the ended runs not archived yet; returns how many were written."""
        from pam_control.runs.archive import archive_runs, parquet_files, run_row_path
        from pam_control.runs.data import connect_ro, get_run

        if not self.db_path.is_file():
            return 0
        con = connect_ro(self.db_path)
        try:
            todo: dict[int, str] = {}
            for (rid,) in con.execute("SELECT id FROM runs WHERE ended IS NOT NULL ORDER BY id"):
                if rid in self.archived:
                    continue
                run = get_run(con, int(rid))
                if run is not None:
                    todo[int(rid)] = run_row_path(self.root, self.rig, run)
        finally:
            con.close()
        if not todo:
            return 0
        # one listing per day folder of the runs to do (not the rig's whole history)
        there: set[str] = set()
        for folder in sorted({row.rsplit("/", 1)[0] for row in todo.values()}):
            there.update(parquet_files(self.fs, folder))
        for rid, row in list(todo.items()):
            if row in there:
                self.archived.add(rid)
                del todo[rid]
        if not todo:
            return 0
        done = archive_runs(self.db_path, self.dest, self.rig, sorted(todo), self.options)
        self.archived.update(r["run_id"] for r in done)
        for r in done:
            log.info("archived run %d (%d ticks) to %s", r["run_id"], r["ticks"], self.dest)
        return len(done)
