"""A service package's public face (``services/<svc>/__init__.py``), built lazily (PEP 562).

A face names what the service offers the rest of the project, each name mapped to the submodule that defines
it; the submodule is imported the first time the name is looked up, so importing the face itself loads
nothing heavy (no torch, numpy, mujoco, transformers, zenoh). A face writes::

    _WHERE = {"load_encoder": "backends", "resolve_model": "sources:resolve"}
    __getattr__, __dir__ = faces.lazy(__name__, _WHERE)

``"module"`` takes the attribute of the same name from that submodule, ``"module:attr"`` another attribute
(a public name for what its module calls e.g. ``run``).
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping
from typing import Any


def lazy(package: str, where: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """(``__getattr__``, ``__dir__``) for the package ``package`` exporting ``where``'s names."""

    def __getattr__(name: str) -> Any:
        spec = where.get(name)
        if spec is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        module, _, attr = spec.partition(":")
        value = getattr(importlib.import_module(f"{package}.{module}"), attr or name)
        setattr(sys.modules[package], name, value)  # looked up once: later reads find it in the module
        return value

    def __dir__() -> list[str]:
        return sorted({*vars(sys.modules[package]), *where})

    return __getattr__, __dir__
