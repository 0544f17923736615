"""Package exports that load on first use (PEP 562).

neucov.config composes the rooms' settings sections, so importing it imports those rooms'
packages; a package whose other modules pull torch, Open3D or scipy exports them lazily, and a
command that only reads its configuration stays quick.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from importlib import import_module
from typing import Any


def lazy_exports(package: str, exports: Mapping[str, str], namespace: dict) -> Callable:
    """A module ``__getattr__`` that imports ``exports[name]`` (a module path) on first access
    and keeps the value in ``namespace`` (the package's globals)."""

    def getattr_(name: str) -> Any:
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(import_module(exports[name]), name)
        namespace[name] = value
        return value

    return getattr_
