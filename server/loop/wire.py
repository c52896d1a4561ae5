"""What crosses between the web process and the loop process: plain data only.

A command is one of the loop's command objects (:mod:`server.port.commands`), the same ones the
loop executes in this process: :func:`encode_command` writes it as its type's name and its fields,
:func:`decode_command` rebuilds it (and so checks it again) from the registry
(:data:`WIRE_COMMANDS`, the only place a command's name is a string). A reply is a tick and a
value; an error is its type's name, its message and its fields.

Objects of the contract (controller settings, references, ARX models) travel as their JSON forms
(``to_dict``) with a tag, and are rebuilt (and so validated again) on the other side. Errors
come back as the same exception types, so the HTTP codes do not depend on where the loop runs.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from pam_control.controllers.base import ConfigBase, GainError
from pam_control.model import ArxModel
from pam_control.references import Reference, ReferenceError
from server.loop.core import CommandError, OpenLoopAbortedError, PaperModeError, ServiceStoppedError
from server.port.commands import COMMANDS, STORE_REQUESTS, Command, StoreRequest

__all__ = [
    "WIRE_COMMANDS",
    "LoopUnavailableError",
    "decode",
    "decode_command",
    "decode_error",
    "encode",
    "encode_command",
    "encode_error",
    "unicode_message",
]

#: The codec's registry: every command type (and the run recorder's requests) by its wire name.
WIRE_COMMANDS: dict[str, type[Command[Any] | StoreRequest[Any]]] = {**COMMANDS, **STORE_REQUESTS}
_WIRE_NAMES: dict[type[Any], str] = {c: n for n, c in WIRE_COMMANDS.items()}

_TAG = "__pam__"


class LoopUnavailableError(ServiceStoppedError):
    """The loop process is not running (it died or is restarting): HTTP 503 with a reason.

    Parameters
    ----------
    reason : str
        Why (``"loop process killed by SIGKILL"``, ...).
    body : dict, optional
        What ``/api/status`` answers meanwhile (``loop.alive`` false, the reason, ...).
    """

    status_code = 503

    def __init__(self, reason: str, body: dict[str, Any] | None = None) -> None:
        super().__init__(f"the control loop is not running: {reason}")
        self.reason = reason
        self.body = body if body is not None else {"loop": {"alive": False, "reason": reason}}


#: Types :func:`encode` passes unchanged (exactly these, not subclasses).
_SCALARS: frozenset[type] = frozenset({bool, int, float, str, type(None)})


def encode(v: Any) -> Any:
    """``v`` as plain data: contract objects tagged, tuples as lists, numpy as Python numbers."""
    t = type(v)
    if t in _SCALARS:
        return v
    # Plain dicts and lists first, their scalars inline: a status carries an experiment's
    # events (up to 10,000 dicts), pushed to the web side several times a second from the loop
    # process, holding the GIL the timing thread needs.
    if t is dict:
        return {
            (k if type(k) is str else str(k)): (x if type(x) in _SCALARS else encode(x))
            for k, x in v.items()
        }
    if t is list or t is tuple:  # a tuple crosses as a list (an open-loop sequence: 6000)
        return [x if type(x) in _SCALARS else encode(x) for x in v]
    # Subclasses as their base types (a trip reason is a str carrying its safe state; numpy's
    # float64 is a float): what crosses is the value, never the class.
    if isinstance(v, bool):
        return bool(v)
    if isinstance(v, int):
        return int(v)
    if isinstance(v, float):
        return float(v)
    if isinstance(v, str):
        return str(v)
    if isinstance(v, ConfigBase):
        return {_TAG: "config", "v": v.to_dict()}
    if isinstance(v, Reference):
        return {_TAG: "reference", "v": v.to_dict()}
    if isinstance(v, ArxModel):
        return {_TAG: "arx", "a": list(v.a), "b": list(v.b), "Ts": v.Ts}
    if isinstance(v, dict):
        return {str(k): encode(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [encode(x) for x in v]
    tolist = getattr(v, "tolist", None)  # numpy arrays and scalars
    if callable(tolist):
        return encode(tolist())
    raise TypeError(f"{type(v).__name__} cannot cross to the loop process (plain data only)")


def decode(v: Any) -> Any:
    """Inverse of :func:`encode` (contract objects rebuilt, and so validated)."""
    if isinstance(v, list):  # scalars inline, as encode writes them (a sequence: 6000 floats)
        return [x if type(x) in _SCALARS else decode(x) for x in v]
    if not isinstance(v, dict):
        return v
    tag = v.get(_TAG)
    if tag is None:
        return {k: (x if type(x) in _SCALARS else decode(x)) for k, x in v.items()}
    if tag == "config":
        from pam_control.controllers.registry import config_from_dict

        return config_from_dict(v["v"])
    if tag == "reference":
        return Reference(**v["v"])
    if tag == "arx":
        return ArxModel(a=tuple(v["a"]), b=tuple(v["b"]), Ts=float(v["Ts"]))
    raise ValueError(f"unknown tag {tag!r} from the loop process")


def encode_command(cmd: Command[Any] | StoreRequest[Any]) -> dict[str, Any]:
    """A command as plain data: ``{"cmd": its type's wire name, "f": its fields}``.

    Raises
    ------
    TypeError
        For anything that is not a registered command.
    """
    name = _WIRE_NAMES.get(type(cmd))
    if name is None:
        raise TypeError(f"{type(cmd).__name__} is not a loop command (server.port.commands)")
    fields = {f.name: getattr(cmd, f.name) for f in dataclasses.fields(cmd)}  # type: ignore[arg-type]
    return {"cmd": name, "f": encode(fields)}


def decode_command(d: dict[str, Any]) -> Command[Any] | StoreRequest[Any]:
    """The command :func:`encode_command` wrote, rebuilt (and so checked again).

    Raises
    ------
    ValueError
        An unknown command name, or a field the command refuses.
    """
    name = d.get("cmd")
    cls = WIRE_COMMANDS.get(name) if isinstance(name, str) else None
    if cls is None:
        known = ", ".join(sorted(WIRE_COMMANDS))
        raise ValueError(f"{name!r} is not a loop command (one of {known})")
    fields = decode(d.get("f") or {})
    if not isinstance(fields, dict):
        raise ValueError(f"the fields of {name} must be an object")
    return cls(**fields)


_BUILTIN_ERRORS: dict[str, type[Exception]] = {
    e.__name__: e
    for e in (ValueError, TypeError, KeyError, LookupError, RuntimeError, TimeoutError, OSError)
}
_COMMAND_ERRORS: dict[str, type[Exception]] = {
    e.__name__: e
    for e in (
        CommandError,
        ServiceStoppedError,
        PaperModeError,
        OpenLoopAbortedError,
        LoopUnavailableError,
    )
}


def _plain_value(x: Any) -> Any:
    try:
        out = encode(x)
    except TypeError:
        return repr(x)
    if isinstance(out, float) and not math.isfinite(out):
        return repr(out)
    return out


def unicode_message(exc: UnicodeError) -> str:
    """What a client is told of text that cannot be encoded (a lone surrogate, ``\\ud800``).

    Parameters
    ----------
    exc : UnicodeError
        The codec's error (its own text names a codec and a byte position, not a field).
    """
    bad = ""
    if isinstance(exc, UnicodeEncodeError):
        bad = f" ({exc.object[exc.start : exc.end]!r})"
    return (
        f"a string holds a lone surrogate{bad}, which is not valid Unicode text; "
        "send text without one"
    )


def encode_error(exc: BaseException) -> dict[str, Any]:
    """An exception as plain data (type name, message, and the fields of the known ones)."""
    d: dict[str, Any] = {"type": type(exc).__name__, "message": str(exc)}
    if isinstance(exc, UnicodeError):  # not the codec's text ("'utf-8' codec can't encode ...")
        return {"type": "ValueError", "message": unicode_message(exc), "family": "value"}
    if isinstance(exc, GainError | ReferenceError):
        d["family"] = "gain" if isinstance(exc, GainError) else "reference"
        d["field"] = exc.field
        d["value"] = _plain_value(exc.value)
        d["bound"] = exc.bound
    elif isinstance(exc, CommandError):
        d["family"] = "command"
        d["status_code"] = int(getattr(exc, "status_code", 409))
    elif isinstance(exc, OpenLoopAbortedError):
        d["family"] = "open_loop"
    elif isinstance(exc, ValueError):
        d["family"] = "value"
    return d


def decode_error(d: dict[str, Any]) -> Exception:
    """The exception :func:`encode_error` described, as the same type where it is known."""
    name = str(d.get("type", "RuntimeError"))
    msg = str(d.get("message", ""))
    family = d.get("family")
    if family == "gain":
        return GainError(str(d["field"]), d.get("value"), str(d["bound"]))
    if family == "reference":
        return ReferenceError(str(d["field"]), d.get("value"), str(d["bound"]))
    if family == "command" or name in _COMMAND_ERRORS:
        cls = _COMMAND_ERRORS.get(name, CommandError)
        err = cls(msg) if cls is not LoopUnavailableError else LoopUnavailableError(msg)
        code = d.get("status_code")
        if code is not None and int(code) != getattr(err, "status_code", None):
            err.status_code = int(code)  # type: ignore[attr-defined]
        return err
    if family == "open_loop":
        return OpenLoopAbortedError(msg)
    if name in _BUILTIN_ERRORS:
        return _BUILTIN_ERRORS[name](msg)
    if family == "value":
        return ValueError(msg)
    return RuntimeError(f"{name}: {msg}")
