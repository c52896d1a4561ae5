"""Where batches of independent tasks run: in this process, or on a Dask cluster.

:func:`pam_control.tune.tune` and :func:`pam_control.studies.sweep` hand their runs to an
:class:`Executor` as one batch of pure tasks and get the results back **in submission order**,
so what they compute does not depend on where, or in which order, the tasks finished: the same
arguments and seed give the same numbers in process and on a cluster.

- :class:`LocalExecutor`: the tasks one after another, here.
- :class:`DaskExecutor`: ``"local"`` starts a :class:`dask.distributed.LocalCluster` on
  127.0.0.1 (``workers`` processes, one thread each); ``"tcp://HOST:PORT"`` uses a running
  scheduler (its workers need this version of pam-control). ``dask`` and ``distributed`` are the
  optional extra ``cluster``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol

__all__ = ["DaskExecutor", "Executor", "LocalExecutor"]


class Executor(Protocol):
    """Runs tasks and returns their results in the order given."""

    def map(self, fn: Callable[..., Any], args: Sequence[tuple[Any, ...]]) -> list[Any]:
        """``[fn(*a) for a in args]``, however it is spread."""
        ...


class LocalExecutor:
    """Tasks one after another in this process."""

    #: One: the tasks run here, in turn.
    n_workers = 1

    def map(self, fn: Callable[..., Any], args: Sequence[tuple[Any, ...]]) -> list[Any]:
        """``[fn(*a) for a in args]``."""
        return [fn(*a) for a in args]

    def close(self) -> None:
        """Nothing to close."""

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DaskExecutor:
    """Tasks on a Dask cluster: a new ``LocalCluster`` or an existing scheduler.

    Parameters
    ----------
    address : str
        ``"local"``: start a :class:`dask.distributed.LocalCluster` of ``workers`` processes
        (one thread each) on 127.0.0.1, closed with this executor; ``"tcp://HOST:PORT"``: connect
        to that scheduler (its workers need this version of pam-control installed).
    workers : int
        Worker processes of a local cluster (>= 1); ignored for an address.

    Notes
    -----
    Needs the optional dependencies ``dask`` and ``distributed`` (the ``cluster`` extra).
    """

    def __init__(self, address: str = "local", workers: int = 2) -> None:
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError as exc:  # pragma: no cover - the extra is in the dev group
            raise ValueError(
                "--dask needs dask and distributed (pip install 'pam-control[cluster]')"
            ) from exc
        self._cluster: Any = None
        if address == "local":
            if workers < 1:
                raise ValueError(f"workers must be >= 1 (got {workers})")
            self._cluster = LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
            )
            self.client: Any = Client(self._cluster)
        elif address.startswith("tcp://"):
            self.client = Client(address)
        else:
            raise ValueError(f"dask must be 'local' or tcp://HOST:PORT (got {address!r})")
        self.address = str(self.client.scheduler.address)
        #: Worker processes: the local cluster's, or those the scheduler had when connected.
        self.n_workers = (
            workers if address == "local" else max(1, len(self.client.scheduler_info()["workers"]))
        )

    def map(self, fn: Callable[..., Any], args: Sequence[tuple[Any, ...]]) -> list[Any]:
        """Submit every task, then gather the results in submission order."""
        futures = [self.client.submit(fn, *a, pure=False) for a in args]
        return list(self.client.gather(futures))

    def close(self) -> None:
        """Close the client and, for ``local``, the cluster."""
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
