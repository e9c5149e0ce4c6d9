"""Package namespaces whose re-exported names are imported on first use (PEP 562).

A package `__init__` that imports all its modules makes every `import package.module`
pay for all of them: `station.srt.sequences` would load the whole SRT pipeline, and the
CLI's `--help` with it. With

    __getattr__, __dir__ = lazy_exports(__name__, {"station.srt.model": ("predict",)})

`from station.srt import predict` still works, and imports station.srt.model only then.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Mapping
from typing import Any


def lazy_exports(
    package: str, exports: Mapping[str, Iterable[str]]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """`__getattr__` and `__dir__` for `package`, re-exporting {module: names}."""
    where = {name: module for module, names in exports.items() for name in names}
    namespace = importlib.import_module(package).__dict__

    def __getattr__(name: str) -> Any:
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value  # found directly from now on
        return value

    def __dir__() -> list[str]:
        return sorted({*namespace, *where})

    return __getattr__, __dir__
