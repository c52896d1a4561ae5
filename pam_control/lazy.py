"""Lazy re-exports for a package's ``__init__`` (PEP 562), so importing it imports nothing.

A package lists each name it re-exports and the submodule it lives in; ``attach`` gives the
module-level ``__getattr__`` and ``__dir__`` that import the submodule on first use. The
``__init__`` keeps its imports under ``if TYPE_CHECKING:`` for mypy and readers. This is what
lets ``pam-control --help`` and ``runs list`` start without numpy.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Iterable, Mapping
from typing import Any

__all__ = ["attach"]


def attach(
    package: str, homes: Mapping[str, str], public: Iterable[str] = ()
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: each name of ``homes`` from its submodule.

    Parameters
    ----------
    package : str
        The package's ``__name__``.
    homes : mapping of str to str
        A re-exported name and the submodule (relative to ``package``) that defines it.
    public : iterable of str
        The package's ``__all__``, listed by ``dir()``.

    Returns
    -------
    tuple
        ``__getattr__(name)``: the name's value, imported and cached in the package on first
        use; any other name that is a submodule of the package is imported as such, else
        ``AttributeError``. ``__dir__()``: the package's globals and ``public``.

    Examples
    --------
    >>> __getattr__, __dir__ = attach("pam_control.plants", {"ArxPlant": "arx"})
    >>> __getattr__("ArxPlant").__name__
    'ArxPlant'
    """
    homes = dict(homes)
    public = tuple(public)

    def getattr_(name: str) -> Any:
        mod = sys.modules[package]
        home = homes.get(name)
        if home is not None:
            value = getattr(importlib.import_module(f"{package}.{home}"), name)
        else:
            try:
                value = importlib.import_module(f"{package}.{name}")
            except ModuleNotFoundError as exc:
                if exc.name != f"{package}.{name}":
                    raise
                raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        mod.__dict__[name] = value
        return value

    def dir_() -> list[str]:
        return sorted({*sys.modules[package].__dict__, *public})

    return getattr_, dir_
