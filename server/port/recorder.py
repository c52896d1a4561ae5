"""The recorder port: what the HTTP side and the jobs use of the run writer, wherever it runs.

The run database has one writer. With the loop in its own process (the default) the writer
lives there, beside the loop, and the web process reaches it by commands
(:mod:`server.port.commands`: ``DeleteRun``, ``SetRunSummary``, ``SetRunMeta``,
``AddAnnotation``, ``FlushRecorder``, ``SetMetaOfRun``) and reads its state from the loop
process's status; in the test process (manual ticks) it is the
:class:`~server.runs.storage.RunStore` and its :class:`~server.runs.storage.ServiceRecorder`
themselves. Both sides implement these two protocols, and
:class:`~server.runs.context.RunsContext` holds them by these types, so a route is written
once for both.

Every change returns a :class:`concurrent.futures.Future` resolved by the writer, in order with
the data queued before it (a route waits for it off the event loop, with a timeout).
"""

from __future__ import annotations

from collections.abc import Mapping
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Protocol

__all__ = ["RunIds", "RunWriter"]


class RunWriter(Protocol):
    """The run database's writer, as the routes and jobs see it (``RunsContext.store``)."""

    #: The run database's file.
    path: Path

    @property
    def current_run_id(self) -> int | None:
        """Database id of the run being recorded (None between runs)."""
        ...

    @property
    def recording(self) -> bool:
        """True while a run is being recorded."""
        ...

    def status(self) -> dict[str, Any]:
        """The writer's figures for ``/api/status``, ``/api/runs`` and ``/metrics``."""
        ...

    def delete_run(self, run_id: int) -> Future[bool]:
        """Delete a run that is not being recorded; True if it existed."""
        ...

    def set_summary(self, run_id: int, summary: Mapping[str, Any]) -> Future[Any]:
        """Merge ``summary`` into a run's stored summary."""
        ...

    def set_meta(self, run_id: int, changes: Mapping[str, str | None]) -> Future[dict[str, Any]]:
        """Set a run's ``label`` / ``notes`` (None clears); the run's row as it is after."""
        ...

    def add_annotation(
        self,
        text: str,
        *,
        run_id: int | None = None,
        t: float | None = None,
        k: int | None = None,
        by: Mapping[str, str] | None = None,
    ) -> Future[dict[str, Any]]:
        """A note on a recorded run, at run time ``t`` (s) or tick ``k``; the stored event."""
        ...

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait (at most ``timeout_s``, s) until everything queued is committed; False if not."""
        ...

    def close(self) -> None:
        """Close the writer (the loop process's closes with the loop: nothing on the web side)."""
        ...


class RunIds(Protocol):
    """The recorder's map from the loop's run numbers to database ids (``RunsContext.recorder``).

    ``db_ids[svc_run]`` resolves to the database id of the loop's run ``svc_run`` once its row
    is written (None if it never was).
    """

    db_ids: dict[int, Future[int | None]]

    def set_meta_of_run(
        self, svc_run: int, changes: Mapping[str, str | None]
    ) -> Future[dict[str, Any] | None]:
        """``label`` / ``notes`` of the loop's run ``svc_run``, written in order after its start."""
        ...
