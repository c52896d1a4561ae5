"""The one HTTP call of the commands that talk to a live server (stdlib ``urllib``).

``pam-control experiment`` (live) and ``pam-control presets`` send their requests through
:func:`request`, so they share one way to reach the server, one token header and one message
for a server that cannot be reached. It is the standard library on purpose: the command line
needs no HTTP package (:mod:`pam_control.client`, for scripts and notebooks, uses httpx).
"""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from typing import Any

__all__ = ["request", "request_json"]


def request(
    method: str,
    url: str,
    token: str | None = None,
    body: Any = None,
    timeout_s: float = 10.0,
    server: str | None = None,
) -> tuple[int, bytes]:
    """One request to the server: its status and raw body, an error status included.

    Parameters
    ----------
    method : str
        ``GET``, ``POST``, ``DELETE`` ...
    url : str
        The whole URL.
    token : str or None
        Sent as ``Authorization: Bearer TOKEN``.
    body : object or None
        Sent as JSON (``Content-Type: application/json``); values JSON does not know as text.
    timeout_s : float
        Of the connection and of each read (s).
    server : str or None
        What the message of an unreachable server names (default: ``url``).

    Returns
    -------
    status : int
        The HTTP status (4xx and 5xx are returned, not raised).
    raw : bytes
        The body.

    Raises
    ------
    OSError
        ``cannot reach the server at URL: REASON`` (refused, unresolvable, timed out).
    """
    data = None if body is None else json.dumps(body, default=str).encode()
    req = urllib.request.Request(url, data=data, method=method)
    if data is not None:
        req.add_header("Content-Type", "application/json")
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as resp:
            return int(resp.status), resp.read()
    except urllib.error.HTTPError as exc:
        return int(exc.code), exc.read()
    except OSError as exc:  # URLError, TimeoutError, ConnectionError ...
        reason = getattr(exc, "reason", exc)
        raise OSError(f"cannot reach the server at {server or url}: {reason}") from None


def request_json(
    method: str,
    url: str,
    token: str | None = None,
    body: Any = None,
    timeout_s: float = 10.0,
    server: str | None = None,
) -> tuple[int, Any]:
    """:func:`request`, the body parsed: ``(status, JSON value)``, or its text if not JSON.

    An empty body is None. Raises as :func:`request`.
    """
    status, raw = request(method, url, token, body, timeout_s, server)
    if not raw:
        return status, None
    try:
        return status, json.loads(raw)
    except ValueError:
        return status, raw.decode("utf-8", errors="replace")
