"""The tuner's own process: ``python -m server.jobs.tune_worker``, started by
:mod:`server.jobs.tune`.

The auto-tuner (:func:`pam_control.tune.tune`) is CPU-bound for minutes. Run in a thread of the
web process it would hold that process's interpreter lock between numpy calls, and the event
loop, the e-stop port's thread and the heartbeat to the loop process would queue behind it; so
it runs here, in a process of its own, at a lower priority (``--nice``), and talks to the web
process over pipes, one JSON object a line:

* stdin: one line, the tune's arguments (:func:`tune_kwargs` reads them); then nothing until
  the web side closes it -- end of input means the web process is gone, and this process exits
  (it never outlives the server that started it);
* stdout: ``{"type": "progress", ...}`` after every evaluation (the tuner's progress record),
  ``{"type": "phase", "phase": "table3"}`` before the optional Table III summary, and last
  ``{"type": "done", "result": {...}}`` (:meth:`~pam_control.tune.TuneResult.to_dict`, the
  CLI's ``--json``) or ``{"type": "failed", "error": "..."}``.

Cancelling is the web side's SIGTERM: there is nothing to save.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import threading
from collections.abc import Mapping
from typing import IO, Any

__all__ = ["main", "tune_kwargs"]


def tune_kwargs(request: Mapping[str, Any]) -> dict[str, Any]:
    """The keyword arguments of :func:`pam_control.tune.tune` for a ``POST /api/tune`` body.

    Parameters
    ----------
    request : mapping
        The validated body (:class:`server.api.routers.tune.TuneRequest` as a dict): ``kind``,
        ``preset``, ``plant``, ``seed``, ``budget``, ``quantile``, ``variants``, ``cells`` (a
        ``"pure:0.8,mixed:0.4"`` text or None), ``fields``, ``method``, ``w_sat``, ``w_du``,
        ``duration_s``, ``start`` (a user preset's settings as JSON, or absent) and
        ``design_model`` (the design model's JSON, or None for Table I).

    Returns
    -------
    dict
        As the CLI passes them (``pam-control tune``): unset weights take
        :class:`~pam_control.tune.CostWeights`' defaults, unset cells all six rows.
    """
    from pam_control.controllers import config_from_dict
    from pam_control.tune import CostWeights, model_from_dict, parse_cells

    w = CostWeights()
    kw: dict[str, Any] = {
        "kind": request.get("kind"),
        "preset_name": request.get("preset"),
        "plant": request["plant"],
        "seed": request["seed"],
        "budget": request["budget"],
        "quantile": request["quantile"],
        "n_variants": request["variants"],
        "fields": request.get("fields") or None,
        "method": request["method"],
        "weights": CostWeights(
            sat=w.sat if request.get("w_sat") is None else float(request["w_sat"]),
            du=w.du if request.get("w_du") is None else float(request["w_du"]),
        ),
        "duration_s": request.get("duration_s"),
    }
    if request.get("cells"):
        kw["cells"] = parse_cells(str(request["cells"]))
    if request.get("start"):  # a user preset's settings, resolved by the route
        kw["start"] = config_from_dict(request["start"], whole=True)
    if request.get("design_model"):  # the current or an identified model, resolved by the route
        kw["model"] = model_from_dict(request["design_model"])
    return kw


def _send(out: IO[str], lock: threading.Lock, msg: Mapping[str, Any]) -> None:
    # NaN / inf (a diverged run's figures) as JSON's extension; the web side cleans them.
    line = json.dumps(msg, default=_default)
    with lock:
        out.write(line + "\n")
        out.flush()


def _default(o: Any) -> Any:
    if hasattr(o, "item"):
        return o.item()
    if hasattr(o, "to_dict"):
        return o.to_dict()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _exit_when_orphaned(stdin: IO[str]) -> None:
    """Block on stdin; at its end (the web process closed it or died), exit at once."""
    try:
        while stdin.readline():
            pass
    finally:
        os._exit(0)


def main(argv: list[str] | None = None) -> int:
    """Read the arguments, tune, report; the exit status is 0 even for a failed tune."""
    ap = argparse.ArgumentParser(prog="python -m server.jobs.tune_worker")
    ap.add_argument("--nice", type=int, default=0, help="niceness increment of this process")
    args = ap.parse_args(argv)
    if args.nice:
        with contextlib.suppress(OSError):  # not allowed here: run at the same priority
            os.nice(args.nice)
    out, lock = sys.stdout, threading.Lock()
    request = json.loads(sys.stdin.readline() or "{}")
    threading.Thread(target=_exit_when_orphaned, args=(sys.stdin,), daemon=True).start()
    try:
        from pam_control.tune import table3_summary, tune

        result = tune(
            **tune_kwargs(request),
            progress=lambda rec: _send(out, lock, {"type": "progress", **rec}),
        )
        if request.get("table3"):
            _send(out, lock, {"type": "phase", "phase": "table3"})
            result.table3 = {
                "start": table3_summary(result.start),
                "tuned": table3_summary(result.controller),
            }
        _send(out, lock, {"type": "done", "result": result.to_dict()})
    except Exception as exc:  # report it: the web side shows the reason
        _send(out, lock, {"type": "failed", "error": f"{type(exc).__name__}: {exc}"})
    return 0


if __name__ == "__main__":  # pragma: no cover - run as a module by server.jobs.tune
    sys.exit(main())
