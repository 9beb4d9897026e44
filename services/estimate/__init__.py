"""Attitude filters: our variants behind one interface (:mod:`.base`), and the peers.

Every module of :mod:`.variants` declares one variant (``VARIANT``, a :class:`~.base.Variant`)
and every module of :mod:`.peers` but ``base`` one peer class (``PEER``): adding a module adds a
filter, and there is no other list. Names are used on the command line and on the bus. Peers
(``vqf``, ``fusion``, ``ahrs_madgwick``) need the ``triax[peers]`` extra when constructed.
"""

from __future__ import annotations

import importlib
import pkgutil

from . import peers, variants
from .base import Attitude, AttitudeFilter, CommonParams, FilterState, Flag, RunResult, Variant


def _modules(package, skip=()):
    for info in pkgutil.iter_modules(package.__path__):
        if not info.name.startswith("_") and info.name not in skip:
            yield importlib.import_module(f"{package.__name__}.{info.name}")


def _discover_variants() -> dict[str, Variant]:
    found = [m.VARIANT for m in _modules(variants)]
    return {v.name: v for v in sorted(found, key=lambda v: (v.order, v.name))}


#: Our variants, in the thesis's order (then by name): name → :class:`Variant`.
VARIANTS: dict[str, Variant] = _discover_variants()
#: Peer filters for comparison (optional extra): name → class.
PEERS: dict[str, type] = {
    c.name: c
    for c in sorted((m.PEER for m in _modules(peers, skip=("base",))),
                    key=lambda c: (c.order, c.name))
}

__all__ = [
    "PEERS",
    "VARIANTS",
    "Attitude",
    "AttitudeFilter",
    "CommonParams",
    "FilterState",
    "Flag",
    "RunResult",
    "Variant",
    "filter_class",
    "make_filter",
]


def filter_class(name: str):
    """The :class:`Variant` or peer class behind a name (both are called as
    ``(rate_hz, params, frame=…, quat0=…)``); a clear error for unknown names."""
    target = VARIANTS.get(name) or PEERS.get(name)
    if target is None:
        known = ", ".join([*VARIANTS, *PEERS])
        raise KeyError(f"unknown filter {name!r}; known: {known}")
    return target


def make_filter(name: str, rate_hz: float, params=None, **kwargs):
    return filter_class(name)(rate_hz, params, **kwargs)
