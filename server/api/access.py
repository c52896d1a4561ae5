"""Who is asking, and whether they may drive: roles, sessions and the control lock.

A lab shares a rig: one operator drives, colleagues watch. Three things decide a request here
(the token itself is checked by :class:`server.api.security.SecurityMiddleware`, which calls in):

- **Role.** ``serve --token T`` is the operator's token; ``--viewer-token V``
  (``PAM_VIEWER_TOKEN``) the viewers'. A viewer gets every read (status, the stream, runs,
  exports, the docs) and, by default, E-STOP (``viewer_estop``): anyone who can see the rig move
  must be able to stop it, the way a lab's red mushroom button is within everyone's reach, not
  only the operator's. Every other change from a viewer is a 403 naming the role.
- **Session.** Who an operator is: the dashboard sends ``X-PAM-Session`` (an id per browser tab)
  and ``X-PAM-Name`` (a name the user chose); a script may send them too. Without them a request
  is the session ``script@<client address>`` (every request of one script from one machine is
  one session).
- **Control lock** (``control_lock``; ``auto``: on when a token is set): one operator session
  drives at a time. The first change takes the lock when it is free; the holder keeps it while
  it makes changes and loses it after ``control_lock_idle_s`` without one. Another operator's
  change is a 409 naming the holder, until it takes over (``POST /api/control/take``), which is
  recorded. E-STOP is never held back by the lock.

Everything here is plain data and bookkeeping on the web process's event loop: no I/O, no
blocking, O(1) per request.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Literal

__all__ = [
    "NAME_HEADER",
    "SESSION_HEADER",
    "Actor",
    "ControlLock",
    "LockHeldError",
    "actor_from_headers",
    "viewer_may",
]

Role = Literal["operator", "viewer"]

SESSION_HEADER = "x-pam-session"
NAME_HEADER = "x-pam-name"
_SESSION_RE = re.compile(r"^[A-Za-z0-9_.:@-]{1,64}$")
_NAME_MAX = 64

#: What a viewer may do besides reading: (method, path) pairs; E-STOP is added by the setting.
_VIEWER_ESTOP = ("POST", "/api/estop")
#: Paths that change nothing although their method is not GET (the lock and role do not apply).
_CONTROL_PATHS = frozenset({"/api/control/take", "/api/control/release"})


@dataclass(frozen=True)
class Actor:
    """Who made a request.

    Attributes
    ----------
    role : {"operator", "viewer"}
        From the token the request carried (``operator`` when the server has no token).
    session : str
        The session id: ``X-PAM-Session``, or ``script@<address>``.
    name : str
        A name for people: ``X-PAM-Name``, or the session id.
    """

    role: Role
    session: str
    name: str

    def to_dict(self) -> dict[str, str]:
        """``{"role", "session", "name"}``, as events and replies carry it."""
        return asdict(self)


def actor_from_headers(role: Role, headers: dict[str, str], client: Any) -> Actor | str:
    """The request's :class:`Actor`, or why its session headers are refused (a 400's message).

    Parameters
    ----------
    role : {"operator", "viewer"}
        The role its token gave.
    headers : dict of str to str
        Lower-case header names to values.
    client : tuple or None
        ASGI ``scope["client"]``: ``(host, port)``.
    """
    session = headers.get(SESSION_HEADER)
    name = headers.get(NAME_HEADER)
    if session is not None:
        session = session.strip()
        if not _SESSION_RE.match(session):
            return (
                f"{SESSION_HEADER}: 1 to 64 characters of letters, digits and _.:@- "
                f"(got {len(session)} characters)"
            )
    else:
        host = client[0] if client else "unknown"
        session = f"script@{host}"
    if name is not None:
        name = name.strip()
        if not name or len(name) > _NAME_MAX or not name.isprintable():
            return f"{NAME_HEADER}: 1 to {_NAME_MAX} printable characters"
    return Actor(role=role, session=session, name=name or session)


def viewer_may(method: str, path: str, viewer_estop: bool) -> bool:
    """True when a viewer may send ``method path``: reads, and E-STOP when it is allowed."""
    if method in ("GET", "HEAD", "OPTIONS"):
        return True
    return viewer_estop and (method, path) == _VIEWER_ESTOP


def is_change(method: str, path: str) -> bool:
    """True for a request that changes the rig or what is recorded (the lock's business)."""
    if method in ("GET", "HEAD", "OPTIONS"):
        return False
    if not path.startswith("/api/"):
        return False
    if path == "/api/layouts" or path.startswith("/api/layouts/"):
        return False  # a layout changes what a page draws, not the rig or its record
    return path != "/api/estop" and path not in _CONTROL_PATHS


class LockHeldError(Exception):
    """Another operator session holds the control lock."""

    def __init__(self, holder: dict[str, Any]) -> None:
        self.holder = holder
        idle = holder.get("idle_s", 0.0)
        super().__init__(
            f"control lock: held by {holder['name']!r} (session {holder['session']}, last change "
            f"{idle:.0f} s ago); POST /api/control/take to take over"
        )


@dataclass
class _Hold:
    actor: Actor
    since: float
    last_change: float


class ControlLock:
    """One operator session drives at a time.

    Parameters
    ----------
    enabled : bool
        False: every operator may change anything (a single-user, tokenless server).
    idle_s : float
        A holder without a change for this long (s) loses the lock to the next operator's change.
    clock : callable, optional
        Wall clock in seconds (tests pass a fake one).
    """

    def __init__(
        self, enabled: bool, idle_s: float, clock: Callable[[], float] = time.time
    ) -> None:
        self.enabled = bool(enabled)
        self.idle_s = float(idle_s)
        self._clock = clock
        self._hold: _Hold | None = None
        #: Called with ``(kind, actor, previous_holder_or_None)`` on take, take-over, release
        #: and lapse: the server records them as events of the run.
        self.listeners: list[Callable[[str, Actor, dict[str, Any] | None], None]] = []

    def _notify(self, kind: str, actor: Actor, previous: dict[str, Any] | None) -> None:
        for fn in list(self.listeners):
            try:
                fn(kind, actor, previous)
            except Exception:
                continue

    def holder(self) -> dict[str, Any] | None:
        """The holder (``role, session, name, since, idle_s``), or None when the lock is free."""
        h = self._hold
        if h is None:
            return None
        now = self._clock()
        return {**h.actor.to_dict(), "since": h.since, "idle_s": max(0.0, now - h.last_change)}

    def check_change(self, actor: Actor) -> None:
        """Let ``actor`` make a change, taking or refreshing the lock; else :class:`LockHeldError`.

        The caller is an operator; viewers are refused before (a 403).
        """
        if not self.enabled:
            return
        now = self._clock()
        h = self._hold
        if h is not None and h.actor.session == actor.session:
            self._hold = _Hold(actor, h.since, now)
            return
        if h is not None and now - h.last_change < self.idle_s:
            holder = self.holder()
            assert holder is not None
            raise LockHeldError(holder)
        previous = self.holder()
        self._hold = _Hold(actor, now, now)
        self._notify("lapsed" if previous else "taken", actor, previous)

    def take(self, actor: Actor) -> dict[str, Any] | None:
        """``actor`` takes the lock (over whoever holds it); the previous holder, if any."""
        previous = self.holder()
        now = self._clock()
        if previous is not None and previous["session"] == actor.session:
            self._hold = _Hold(actor, self._hold.since if self._hold else now, now)
            return None
        self._hold = _Hold(actor, now, now)
        self._notify("taken over" if previous else "taken", actor, previous)
        return previous

    def release(self, actor: Actor) -> bool:
        """``actor`` lets the lock go; False when it did not hold it."""
        h = self._hold
        if h is None or h.actor.session != actor.session:
            return False
        previous = self.holder()
        self._hold = None
        self._notify("released", actor, previous)
        return True

    def snapshot(self, actor: Actor | None = None) -> dict[str, Any]:
        """``{"enabled", "idle_s", "holder", "you"}`` for ``GET /api/control``."""
        holder = self.holder()
        return {
            "enabled": self.enabled,
            "idle_limit_s": self.idle_s,
            "holder": holder,
            "you": actor.to_dict() if actor else None,
            "you_hold": bool(actor and holder and holder["session"] == actor.session),
        }
