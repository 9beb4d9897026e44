"""Attitude filters: our variants behind one interface (:mod:`.base`), and the peers.

Every module of :mod:`.variants` declares one variant (``VARIANT``, a :class:`~.base.Variant`)
and every module of :mod:`.peers` but ``base`` one peer class (``PEER``): adding a module adds a
filter, and there is no other list. Names are used on the command line and on the bus. Peers
(``vqf``, ``fusion``, ``ahrs_madgwick``) need the ``triax[peers]`` extra when constructed.
"""

from __future__ import annotations

import importlib
import pkgutil

#: what ``from triax.services.estimate import …`` gives, imported when first asked for: the
#: filters need numba, and importing this package (for ``triax estimate --help``, say) must not
_FROM_BASE = ("Attitude", "AttitudeFilter", "CommonParams", "FilterState", "Flag", "RunResult",
              "Variant")

__all__ = [
    "PEERS",
    "VARIANTS",
    *_FROM_BASE,
    "filter_class",
    "make_filter",
]


def _modules(package, skip=()):
    for info in pkgutil.iter_modules(package.__path__):
        if not info.name.startswith("_") and info.name not in skip:
            yield importlib.import_module(f"{package.__name__}.{info.name}")


def _discover_variants() -> dict:
    from . import variants

    found = [m.VARIANT for m in _modules(variants)]
    return {v.name: v for v in sorted(found, key=lambda v: (v.order, v.name))}


def _discover_peers() -> dict:
    from . import peers

    return {c.name: c for c in sorted((m.PEER for m in _modules(peers, skip=("base",))),
                                      key=lambda c: (c.order, c.name))}


def __getattr__(name: str):
    """``VARIANTS`` (our variants in the thesis's order, then by name: name → Variant),
    ``PEERS`` (peer filters for comparison, an optional extra: name → class) and the classes of
    :mod:`.base`, on first use."""
    if name == "VARIANTS":
        value = _discover_variants()
    elif name == "PEERS":
        value = _discover_peers()
    elif name in _FROM_BASE:
        from . import base

        value = getattr(base, name)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def filter_class(name: str):
    """The :class:`Variant` or peer class behind a name (both are called as
    ``(rate_hz, params, frame=…, quat0=…)``); a clear error for unknown names."""
    from . import PEERS, VARIANTS

    target = VARIANTS.get(name) or PEERS.get(name)
    if target is None:
        known = ", ".join([*VARIANTS, *PEERS])
        raise KeyError(f"unknown filter {name!r}; known: {known}")
    return target


def make_filter(name: str, rate_hz: float, params=None, **kwargs):
    return filter_class(name)(rate_hz, params, **kwargs)
