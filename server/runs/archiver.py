"""``serve --archive DIR``: every ended run written to the lab archive, from the web process.

A daemon thread reads the run database (read-only, as every reader does) every ``interval_s``
and archives the runs that ended since it last looked (:func:`pam_control.archive.archive_runs`:
Parquet by rig and day, atomic renames). It never touches the recorder or the loop: archiving a
long run takes its time in this thread, and a failure (a full or unreachable archive) is logged
and tried again at the next look. A run already in the archive (its row file is there) is not
written again, so a restart does not redo the archive.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

__all__ = ["Archiver"]

log = logging.getLogger("pam_control.server.archiver")


class Archiver:
    """The archiving thread of ``serve --archive``.

    Parameters
    ----------
    db_path : Path
        The run database.
    dest : Path
        The archive's folder.
    rig : str
        This rig's name.
    interval_s : float
        Seconds between looks at the database.
    """

    def __init__(self, db_path: Path, dest: Path, rig: str, interval_s: float = 2.0) -> None:
        from pam_control.archive import check_rig

        self.db_path = Path(db_path)
        self.dest = Path(dest)
        self.rig = check_rig(rig)
        self.interval_s = float(interval_s)
        self.archived: set[int] = set()
        self.errors = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pam-archiver", daemon=True)

    def start(self) -> Archiver:
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 10.0) -> None:
        """Look once more (a run ended by shutdown is archived), then end the thread."""
        self._stop.set()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            stopping = self._stop.wait(self.interval_s)
            try:
                self.archive_new()
            except Exception as exc:  # tried again at the next look
                self.errors += 1
                log.warning("archive %s: %s", self.dest, exc)
            if stopping:
                return

    def archive_new(self) -> int:
        """Archive the ended runs not archived yet; returns how many were written."""
        from pam_control.archive import archive_runs, run_file_stem
        from pam_control.rundata import connect_ro, get_run

        if not self.db_path.is_file():
            return 0
        con = connect_ro(self.db_path)
        try:
            todo = []
            for (rid,) in con.execute("SELECT id FROM runs WHERE ended IS NOT NULL ORDER BY id"):
                if rid in self.archived:
                    continue
                run = get_run(con, int(rid))
                if run is None:
                    continue
                date = str(run.get("started_at") or "")[:10] or "unknown"
                row = (
                    self.dest / "runs" / f"rig={self.rig}" / f"date={date}"
                    / f"{run_file_stem(self.rig, run)}.parquet"
                )  # fmt: skip
                if row.exists():
                    self.archived.add(int(rid))
                else:
                    todo.append(int(rid))
        finally:
            con.close()
        if not todo:
            return 0
        done = archive_runs(self.db_path, self.dest, self.rig, todo)
        self.archived.update(r["run_id"] for r in done)
        for r in done:
            log.info("archived run %d (%d ticks) to %s", r["run_id"], r["ticks"], self.dest)
        return len(done)
