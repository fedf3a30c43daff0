"""Package attributes imported on first use (PEP 562), so that importing a package, or the
command line's parser, does not import torch or torchrl."""

from __future__ import annotations

import importlib
from collections.abc import Callable


def lazy_exports(namespace: dict, table: dict[str, str]) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for a package whose ``namespace`` (its ``globals()``) exports
    ``name`` from the module ``table[name]``; a name once looked up is kept in the namespace."""
    package = namespace["__name__"]

    def __getattr__(name: str):
        module = table.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted({*namespace, *table})

    return __getattr__, __dir__
