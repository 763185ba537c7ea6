"""Which ``BeliefConfig`` options a component reads, declared beside its code, and the options a config leaves unused.

A belief component (a summary, a transition cell, an observation update, an f_obs form) is a class in a registry
``{name: class}``; the config picks one by name (``summary``, ``cell``, ``compatibility``, ``fobs``). Each class
declares, as :class:`DeclaresOptions` attributes:

* ``options``: the config fields it reads that other entries of its registry may not, each with the one-line reason
  a config that picks another entry is told (``{summary!r}``-style fields of the config are filled in);
* ``reasons``: its own words for options of the other entries that it does not read (they replace theirs);
* ``unused_options(config)``: the options it owns that this config, although it picks it, does not use (an MGF
  option of the other activation, say).

:func:`unused_in` turns one registry and the picked name into ``{field: reason}``;
:func:`dpfrl.belief.particle_filter.unused_options` does it for every registry of a ``BeliefConfig``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

__all__ = ["DeclaresOptions", "register_in", "unused_in"]


class DeclaresOptions:
    """A registered belief component that declares the config options it reads (module docstring)."""

    options: ClassVar[Mapping[str, str]] = {}
    """The config fields this component reads that other entries of its registry may not, each with the reason
    shown when a config picks another entry."""
    reasons: ClassVar[Mapping[str, str]] = {}
    """This component's reasons for the options of other entries that it does not read (they replace theirs)."""

    @classmethod
    def unused_options(cls, config: Any) -> dict[str, str]:
        """The options this component owns that ``config`` (which picks it) does not use, with their reasons."""
        return {}


def register_in(registry: dict[str, Any], what: str, name: str):
    """Class decorator: enter the class in ``registry`` as ``name`` (``what`` names the registry in the error when
    another class already has the name)."""
    def register(cls):
        if name in registry and registry[name] is not cls:
            raise ValueError(f"{what} {name!r} is already registered ({registry[name].__name__})")
        registry[name] = cls
        return cls
    return register


def unused_in(registry: Mapping[str, type[DeclaresOptions]], picked: str, config: Any) -> dict[str, str]:
    """``{field: reason}`` for the options of ``registry``'s entries that ``config``, which picks the entry
    ``picked``, does not use: those of the other entries that the picked one does not read, then the picked
    entry's own :meth:`~DeclaresOptions.unused_options`."""
    chosen = registry[picked]
    values = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    out: dict[str, str] = {}
    for cls in registry.values():
        for field, reason in cls.options.items():
            if cls is not chosen and field not in chosen.options:
                out[field] = chosen.reasons.get(field, reason).format(**values)
    out.update(chosen.unused_options(config))
    return out
