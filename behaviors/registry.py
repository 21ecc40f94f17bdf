"""Leaf types by name, for the YAML loader.

Every module in the ``behaviors`` package registers its leaves with ``@register``; the loader asks
:func:`default_registry`, which imports them all, so a new behaviour module needs no wiring.
"""

from __future__ import annotations

import importlib
import pkgutil

from behaviors.base import RaceBehaviour

_LEAVES: dict[str, type[RaceBehaviour]] = {}


def register(cls: type[RaceBehaviour]) -> type[RaceBehaviour]:
    """Class decorator: make ``cls`` available to trees under its class name."""
    name = cls.__name__
    if name in _LEAVES and _LEAVES[name] is not cls:
        raise ValueError(f"two behaviours are registered as {name!r}: {_LEAVES[name]} and {cls}")
    _LEAVES[name] = cls
    return cls


def default_registry() -> dict[str, type[RaceBehaviour]]:
    """Every registered leaf, after importing every module of the behaviors package."""
    import behaviors

    for info in pkgutil.iter_modules(behaviors.__path__):
        importlib.import_module(f"behaviors.{info.name}")
    return dict(_LEAVES)
