"""What every controller is: a Protocol, its settings' fields, and the reference preview.

A controller kind is a class implementing :class:`Controller` plus a frozen settings class whose
fields are declared once as :class:`Param` records. Those records are the one source of truth for
a field: the settings' own validation, the REST schemas, the CLI options and the dashboard's form
are all generated from them (:mod:`pam_control.controllers.registry`).

Angles in degrees, commands in volts, times in seconds.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Literal, Protocol, runtime_checkable

from ..model import ArxModel

if TYPE_CHECKING:  # an annotation only (RefWindow's reference)
    from ..references import Trajectory

__all__ = [
    "ConfigBase",
    "Controller",
    "GainError",
    "Param",
    "RefWindow",
    "param_default",
]


class GainError(ValueError):
    """A controller setting is out of bounds. ``field`` names it, ``bound`` states the bound."""

    def __init__(self, field: str, value: object, bound: str) -> None:
        self.field = field
        self.value = value
        self.bound = bound
        super().__init__(f"{field} must be {bound} (got {value!r})")


def _fmt(x: float) -> str:
    return f"{x:g}"


@dataclass(frozen=True)
class Param:
    """One settings field of a controller kind: its type, default, bounds, unit and meaning.

    Parameters
    ----------
    name : str
        Field name (the JSON key, the dataclass attribute, ``--name`` on the CLI).
    default : object
        Default value.
    doc : str
        One line for forms and help.
    unit : str
        Physical unit ("deg", "V", "V/s", "rad/s", "ticks", ...), "" if none.
    type : {"float", "int", "choice"}
        Value type.
    lo, hi : float or None
        Bounds; None for none.
    lo_open, hi_open : bool
        Exclusive bound (``lo < x`` instead of ``lo <= x``).
    nullable : bool
        ``None`` is allowed (meaning "off" or "derived").
    choices : tuple of str
        The allowed values of a ``choice`` field.
    required : bool
        A whole configuration (``PUT``) must give it; otherwise the default applies.
    """

    name: str
    default: object
    doc: str
    unit: str = ""
    type: Literal["float", "int", "choice"] = "float"
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    nullable: bool = False
    choices: tuple[str, ...] = ()
    required: bool = False

    def bound(self) -> str:
        """The bound as text: ``> 0``, ``in (0, 1)``, ``one of 'paper', 'safe'`` ..."""
        if self.type == "choice":
            return "one of " + ", ".join(repr(c) for c in self.choices)
        unit = f" {self.unit}" if self.unit and self.unit not in ("-", "") else ""
        null = " or null" if self.nullable else ""
        kind = "an integer " if self.type == "int" else ""
        if self.lo is not None and self.hi is not None:
            lb = "(" if self.lo_open else "["
            rb = ")" if self.hi_open else "]"
            return f"{kind}in {lb}{_fmt(self.lo)}, {_fmt(self.hi)}{rb}{unit}{null}"
        if self.lo is not None:
            return f"{kind}{'>' if self.lo_open else '>='} {_fmt(self.lo)}{unit}{null}"
        if self.hi is not None:
            return f"{kind}{'<' if self.hi_open else '<='} {_fmt(self.hi)}{unit}{null}"
        return f"{kind or 'a number '}{null}".strip()

    def check(self, value: object) -> Any:
        """Validate ``value``; returns it normalised (float, int or str).

        Raises
        ------
        GainError
            Naming this field and its bound.
        """
        if value is None:
            if self.nullable:
                return None
            raise GainError(self.name, value, self.bound())
        if self.type == "choice":
            if value not in self.choices:
                raise GainError(self.name, value, self.bound())
            return value
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise GainError(self.name, value, "an integer" if self.type == "int" else "a number")
        if self.type == "int":
            if isinstance(value, float) and not value.is_integer():
                raise GainError(self.name, value, "an integer")
            v: float = int(value)
        else:
            if not math.isfinite(value):
                raise GainError(self.name, value, "finite")
            v = float(value)
        lo, hi = self.lo, self.hi
        if lo is not None and (v <= lo if self.lo_open else v < lo):
            raise GainError(self.name, value, self.bound())
        if hi is not None and (v >= hi if self.hi_open else v > hi):
            raise GainError(self.name, value, self.bound())
        return v

    def describe(self) -> dict[str, Any]:
        """A JSON description for forms: name, type, default, bounds, unit, doc."""
        d: dict[str, Any] = {
            "name": self.name,
            "type": self.type,
            "default": self.default,
            "doc": self.doc,
            "unit": self.unit,
            "nullable": self.nullable,
            "required": self.required,
            "bound": self.bound(),
        }
        if self.type == "choice":
            d["choices"] = list(self.choices)
        for key, val, open_ in (("min", self.lo, self.lo_open), ("max", self.hi, self.hi_open)):
            if val is not None:
                d[key] = val
                d[f"{key}_exclusive"] = open_
        return d


def param_default(params: Sequence[Param], name: str) -> Any:
    """The default of field ``name`` as its :class:`Param` record writes it.

    A settings dataclass takes each field's default from here (``lam: float =
    param_default(HW_PARAMS, "lam")``), so a default is written once, in its record.

    Raises
    ------
    KeyError
        If no record of ``params`` is named ``name``.

    Examples
    --------
    >>> param_default((Param("k", 0.5, "a gain"),), "k")
    0.5
    """
    for p in params:
        if p.name == name:
            return p.default
    raise KeyError(f"no Param named {name!r} among {', '.join(p.name for p in params)}")


class ConfigBase:
    """Shared behaviour of the frozen settings dataclasses: validation from ``PARAMS``.

    Subclasses are ``@dataclass(frozen=True)`` with a ``kind`` field and one field per entry of
    ``PARAMS`` (same names, same order); ``kind`` must be one of ``KINDS``.
    """

    KINDS: ClassVar[tuple[str, ...]] = ()
    PARAMS: ClassVar[tuple[Param, ...]] = ()
    kind: str

    def __post_init__(self) -> None:
        if self.kind not in self.KINDS:
            raise GainError("type", self.kind, "one of " + ", ".join(map(repr, self.KINDS)))
        for p in self.PARAMS:
            object.__setattr__(self, p.name, p.check(getattr(self, p.name)))
        self._check()

    def _check(self) -> None:
        """Cross-field checks (none by default)."""

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The settings fields (without ``type``), in order."""
        return tuple(p.name for p in cls.PARAMS)

    def inactive_fields(self) -> dict[str, str]:
        """The fields these settings hold but do not use, each with why (``{}``: all act).

        A field is inactive when another setting switches off the part of the law that reads it
        (a boundary layer in the paper's mode, say); a command that is given one is refused
        rather than ignored (``pam-control``'s options).
        """
        return {}

    def to_dict(self) -> dict[str, object]:
        """The contract's JSON form: ``type`` first, then every field."""
        return {"type": self.kind, **{p.name: getattr(self, p.name) for p in self.PARAMS}}

    def with_changes(self, **changes: object) -> Any:
        """A copy with ``changes`` (``type`` accepted for ``kind``), validated.

        Raises
        ------
        GainError
            For an unknown field or a value out of bounds.
        """
        ch = dict(changes)
        if "type" in ch:
            ch["kind"] = ch.pop("type")
        names = set(self.field_names()) | {"kind"}
        for name in ch:
            if name not in names:
                raise GainError(
                    name,
                    ch[name],
                    f"a field of type {self.kind!r} ({', '.join(self.field_names())})",
                )
        return dataclasses.replace(self, **ch)  # type: ignore[type-var]


class RefWindow:
    """The planned reference around tick k: ``at(i)`` is r at ``(k + i) Ts`` (reference clock).

    ``k`` counts ticks since the reference started; ``i`` may be negative or fractional
    (``at(0.5)``: the middle of the hold interval). Times are formed as ``(k + i) * Ts`` so that
    an integer ``i`` gives exactly the time the batch runner uses.
    """

    __slots__ = ("Ts", "k", "reference")

    def __init__(self, reference: Trajectory, k: int, Ts: float) -> None:
        self.reference = reference
        self.k = k
        self.Ts = Ts

    def at(self, i: float) -> float:
        """Reference (deg) ``i`` ticks from now."""
        return self.reference.value((self.k + i) * self.Ts)


@runtime_checkable
class Controller(Protocol):
    """What the tick function needs from a control law.

    After :meth:`update` the attributes hold the tick's internal terms for the stream and the
    trace: ``e`` (deg, the error the law acts on), ``s`` (its sliding variable or equivalent),
    ``p_hat`` (its disturbance estimate in the units of eq. (3), deg), ``u_raw`` (V, before
    limits) and ``u`` (V, the applied command).
    """

    e: float
    s: float
    p_hat: float
    u_raw: float
    u: float

    @property
    def config(self) -> Any:
        """The settings in force (a :class:`ConfigBase` subclass)."""
        ...

    @property
    def model(self) -> ArxModel:
        """The design model in force."""
        ...

    def update(self, y_k: float, ref: RefWindow) -> float:
        """One tick: measured angle y_k (deg) in, applied command u_k (V) out."""
        ...

    def reset(self, u_prev: float = 0.0) -> None:
        """Forget the history; ``u_prev`` is the command now applied (V), for a bumpless start."""

    def configure(self, config: Any) -> None:
        """Change settings from the next tick on, keeping the state (bumpless)."""

    def set_model(self, model: ArxModel) -> None:
        """Switch the design model from the next tick on."""

    def signals(self) -> Mapping[str, float]:
        """Named internal signals of the last tick (for status and plots)."""
        ...
