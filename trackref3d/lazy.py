"""Packages that import their modules only when one of their names is first asked for (PEP 562).

A package lists where each public name lives and binds the module hooks this returns::

    __getattr__, __dir__ = lazy_names(__name__, {"track_scene": "api", ...})

so that importing the package imports none of its modules (no torch for a registry look-up). The
first access of a name imports its module and keeps the value in the package's namespace.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping
from typing import Any


def lazy_names(package: str, where: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """The ``__getattr__`` and ``__dir__`` of ``package``, whose public name ``n`` lives in its
    module ``where[n]`` (relative to the package)."""
    namespace = sys.modules[package].__dict__

    def __getattr__(name: str) -> Any:
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{module}"), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted({*namespace, *where})

    return __getattr__, __dir__
