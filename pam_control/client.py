"""A small Python client of the live server, for scripts and Jupyter notebooks.

It speaks the server's public contract only (REST and the ``/ws`` stream, docs/design.md
section 5), with ``httpx`` and ``websockets``; it imports nothing of the server and nothing of the
numerics but the trace columns, so it sits in a layer of its own at the top of ``pam_control``.
Unlike the rest of the package it does I/O: it is the one module that talks to a server.
``httpx`` comes with ``pip install pam-control[notebook]`` (with pandas, for
:meth:`Samples.to_pandas`).

Example
-------
>>> from pam_control.client import Client                       # doctest: +SKIP
>>> c = Client("http://127.0.0.1:8000")                         # doctest: +SKIP
>>> c.set_controller(preset="hardware")                          # doctest: +SKIP
>>> c.start()                                                    # doctest: +SKIP
>>> live = c.stream(2.0)          # 2 s of ticks as numpy arrays  # doctest: +SKIP
>>> c.load(5.0)                   # a load step at the next tick  # doctest: +SKIP
>>> c.stop()                                                     # doctest: +SKIP
>>> run = c.runs()[0]                                            # doctest: +SKIP
>>> df = c.samples(run["id"]).to_pandas()                        # doctest: +SKIP

Every call returns the server's JSON reply (a dict); a reply of 400 or more raises
:class:`ClientError` with the server's one-line ``message``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any
from urllib.parse import urlencode, urlsplit, urlunsplit

import httpx
import numpy as np

from .loop import TRACE_COLUMNS

__all__ = ["Client", "ClientError", "Samples"]


class ClientError(Exception):
    """The server refused a request: ``status`` (HTTP), ``message`` (its one line), ``body``."""

    def __init__(self, status: int, message: str, body: Any = None) -> None:
        self.status = status
        self.message = message
        self.body = body
        super().__init__(f"{status}: {message}")


class Samples(dict[str, np.ndarray]):
    """Trace columns as numpy arrays (``k`` int64, the rest float64, NaN where the server has
    null), in :data:`~pam_control.loop.TRACE_COLUMNS` order; ``Ts`` the sample time (s)."""

    Ts: float = 0.005

    def to_pandas(self) -> Any:
        """A ``pandas.DataFrame`` of the columns, indexed by ``k`` (needs pandas).

        Raises
        ------
        ImportError
            When pandas is not installed (``pip install pam-control[notebook]``).
        """
        try:
            import pandas as pd
        except ImportError:
            raise ImportError(
                "to_pandas needs pandas (pip install pam-control[notebook])"
            ) from None
        return pd.DataFrame({c: v for c, v in self.items() if c != "k"}, index=self["k"])


def _column(name: str, values: Sequence[Any]) -> np.ndarray:
    if name == "k":
        return np.asarray(values, dtype=np.int64)
    return np.array([math.nan if v is None else v for v in values], dtype=np.float64)


class Client:
    """The live server at ``base_url`` (``http://127.0.0.1:8000``).

    Parameters
    ----------
    base_url : str
        The server's address.
    token : str, optional
        The server's token (``PAM_TOKEN``), sent as ``Authorization: Bearer``.
    timeout_s : float
        Timeout of each request (s).
    """

    def __init__(self, base_url: str, token: str | None = None, timeout_s: float = 30.0) -> None:
        self.base_url = base_url.rstrip("/")
        self.token = token
        self.timeout_s = float(timeout_s)
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout_s)

    def close(self) -> None:
        """Close the HTTP connection pool."""
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- plumbing -------------------------------------------------------------------------------
    def request(
        self, method: str, path: str, body: Any = None, params: Mapping[str, Any] | None = None
    ) -> Any:
        """One request; the JSON reply (None for an empty one).

        Raises
        ------
        ClientError
            For a reply of 400 or more, with the server's ``message``.
        """
        r = self._http.request(method, path, json=body, params=params)
        if r.status_code >= 400:
            try:
                data = r.json()
            except ValueError:
                data = r.text
            msg = data.get("message") or data.get("detail") if isinstance(data, dict) else data
            raise ClientError(r.status_code, str(msg or r.reason_phrase), data)
        if not r.content:
            return None
        return r.json()

    # -- run control ----------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """``GET /api/status``: state, k, controller, reference, load, loop timing, alarms."""
        return dict(self.request("GET", "/api/status"))

    def start(self) -> dict[str, Any]:
        """``POST /api/start``: start a run; the reply's ``k`` is its first tick."""
        return dict(self.request("POST", "/api/start"))

    def stop(self) -> dict[str, Any]:
        """``POST /api/stop``: end the run (the valves hold)."""
        return dict(self.request("POST", "/api/stop"))

    def estop(self) -> dict[str, Any]:
        """``POST /api/estop``: the emergency stop."""
        return dict(self.request("POST", "/api/estop"))

    def reset(self) -> dict[str, Any]:
        """``POST /api/reset``: the plant and the law back to rest."""
        return dict(self.request("POST", "/api/reset"))

    def set_controller(
        self,
        body: Mapping[str, Any] | None = None,
        *,
        preset: str | None = None,
        confirm_paper: bool = False,
        **fields: Any,
    ) -> dict[str, Any]:
        """``PUT /api/controller``: a preset, or a whole body of any kind.

        Parameters
        ----------
        body : mapping, optional
            ``{"type": KIND, field: value, ...}``.
        preset : str, optional
            A preset's name (``"hardware"``, ...) instead of a body.
        confirm_paper : bool
            Confirm the paper's mode on a real rig (``?confirm=paper``).
        **fields
            Fields added to ``body`` (``type="asmc", k_sw=0.3``).
        """
        if preset is not None:
            if body or fields:
                raise ValueError("give either preset or a controller body, not both")
            payload: dict[str, Any] = {"preset": preset}
        else:
            payload = {**(body or {}), **fields}
        params = {"confirm": "paper"} if confirm_paper else None
        return dict(self.request("PUT", "/api/controller", payload, params))

    def patch_controller(self, **fields: Any) -> dict[str, Any]:
        """``PATCH /api/controller``: change some fields (bumpless, at the next tick)."""
        return dict(self.request("PATCH", "/api/controller", fields))

    def set_reference(self, body: Mapping[str, Any] | None = None, **fields: Any) -> dict[str, Any]:
        """``PUT /api/reference``: ``kind``, ``amplitude_deg``, ``freq_hz``, ... (see REST)."""
        return dict(self.request("PUT", "/api/reference", {**(body or {}), **fields}))

    def load(self, mass_kg: float) -> dict[str, Any]:
        """``POST /api/load``: a load step to ``mass_kg`` (kg) at the next tick."""
        return dict(self.request("POST", "/api/load", {"mass_kg": float(mass_kg)}))

    def experiment(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """``POST /api/experiments``: run a scheduled experiment on the live plant.

        ``body`` is ``{"controller": {...}, "reference": {...}, "duration_s": T, "events":
        [{"t": 5.0, "load": {"mass_kg": 5}}, ...]}`` (the scenario format, docs/runs.md).
        """
        return dict(self.request("POST", "/api/experiments", dict(body)))

    # -- recorded runs --------------------------------------------------------------------------
    def runs(self, limit: int = 50, offset: int = 0) -> list[dict[str, Any]]:
        """``GET /api/runs``: recorded runs, newest first."""
        data = self.request("GET", "/api/runs", params={"limit": limit, "offset": offset})
        return list(data["runs"])

    def run(self, run_id: int) -> dict[str, Any]:
        """``GET /api/runs/{id}``: settings, events, metrics and segments of one run."""
        return dict(self.request("GET", f"/api/runs/{int(run_id)}"))

    def samples(
        self, run_id: int, columns: Sequence[str] = TRACE_COLUMNS, step: int = 1
    ) -> Samples:
        """A recorded run's samples as numpy arrays (paged through ``/api/runs/{id}/samples``).

        Parameters
        ----------
        run_id : int
            The run.
        columns : sequence of str
            Trace columns (``k`` always comes too).
        step : int
            Keep every ``step``-th tick.
        """
        cols = ["k", *[c for c in columns if c != "k"]]
        parts: dict[str, list[Any]] = {c: [] for c in cols}
        offset: int | None = 0
        while offset is not None:
            q = {"offset": offset, "limit": 100_000, "step": step, "columns": ",".join(cols)}
            data = self.request("GET", f"/api/runs/{int(run_id)}/samples", params=q)
            for c in cols:
                parts[c].extend(data[c])
            offset = data.get("next_offset")
        out = Samples({c: _column(c, parts[c]) for c in cols})
        out.Ts = float(self.run(run_id).get("Ts") or 0.005)
        return out

    # -- the live stream ------------------------------------------------------------------------
    def ws_url(self) -> str:
        """The stream's address (``ws://HOST:PORT/ws``)."""
        u = urlsplit(self.base_url)
        scheme = "wss" if u.scheme == "https" else "ws"
        query = urlencode({"token": self.token}) if self.token else ""
        return urlunsplit((scheme, u.netloc, u.path.rstrip("/") + "/ws", query, ""))

    def stream(
        self,
        seconds: float,
        columns: Sequence[str] = TRACE_COLUMNS,
        events: list[Any] | None = None,
    ) -> Samples:
        """The next ``seconds`` of the live loop from ``/ws``, as numpy arrays.

        The length is counted in ticks (``round(seconds / Ts)``, the loop's clock), not on this
        machine's clock; every tick the server sends in that span is there, in order.

        Parameters
        ----------
        seconds : float
            How much of the loop to collect (s), > 0.
        columns : sequence of str
            Trace columns to keep (``k`` always).
        events : list, optional
            If given, the ``event`` messages received meanwhile are appended to it.

        Raises
        ------
        ClientError
            When the server closes the stream, or reports a ``gap`` (this client fell behind
            and ticks were dropped).
        """
        from websockets.sync.client import connect

        if not (math.isfinite(seconds) and seconds > 0):
            raise ValueError(f"seconds must be > 0 (got {seconds!r})")
        cols = ["k", *[c for c in columns if c != "k"]]
        parts: dict[str, list[Any]] = {c: [] for c in cols}
        Ts = 0.005
        n_want: int | None = None
        got = 0
        with connect(self.ws_url(), open_timeout=self.timeout_s, max_size=2**24) as ws:
            while n_want is None or got < n_want:
                try:
                    raw = ws.recv(timeout=self.timeout_s)
                except TimeoutError:
                    msg_ = f"no message on {self.ws_url()} in {self.timeout_s} s"
                    raise ClientError(0, msg_) from None
                except Exception as exc:
                    raise ClientError(0, f"the stream closed: {exc}") from None
                msg = json.loads(raw)
                kind = msg.get("type")
                if kind == "hello":
                    st = msg.get("status") or {}
                    model = st.get("model") or {}
                    Ts = float(model.get("Ts") or Ts)
                    n_want = max(1, round(seconds / Ts))
                elif kind == "samples" and n_want is not None:
                    take = min(int(msg["n"]), n_want - got)
                    for c in cols:
                        parts[c].extend(msg[c][:take])
                    got += take
                elif kind == "event" and events is not None:
                    events.append(msg)
                elif kind == "gap":
                    raise ClientError(0, f"the stream dropped ticks: {msg}")
        out = Samples({c: _column(c, parts[c]) for c in cols})
        out.Ts = Ts
        return out
