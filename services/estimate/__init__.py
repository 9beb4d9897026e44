"""Attitude filters: the thesis's five variants and ``eskf`` behind one interface (:mod:`.base`).

Variant names are used on the command line and on the bus. Peer filters (``vqf``, ``fusion``,
``ahrs_madgwick``) live in :mod:`.peers`, need the ``triax[peers]`` extra, and are only imported
when asked for by name.
"""

from __future__ import annotations

import importlib

from .base import Attitude, AttitudeFilter, CommonParams, Flag, RunResult

#: Our variants, in the thesis's order: name → "module:Class".
VARIANTS = {
    "gauss_newton": "gauss_newton:GaussNewton",
    "madgwick": "madgwick:Madgwick",
    "ekf_quaternion": "ekf_quaternion:EkfQuaternion",
    "ekf_dcm": "ekf_dcm:EkfDcm",
    "ekf_dcm_ext": "ekf_dcm_ext:EkfDcmExt",
    "eskf": "eskf:Eskf",
}
#: Peer filters for comparison (optional extra): name → "module:Class".
PEERS = {
    "vqf": "peers:VqfPeer",
    "fusion": "peers:FusionPeer",
    "ahrs_madgwick": "peers:AhrsMadgwickPeer",
}

__all__ = [
    "PEERS",
    "VARIANTS",
    "Attitude",
    "AttitudeFilter",
    "CommonParams",
    "Flag",
    "RunResult",
    "filter_class",
    "make_filter",
]


def filter_class(name: str) -> type:
    """The class behind a variant or peer name; a clear error for unknown or missing ones."""
    target = VARIANTS.get(name) or PEERS.get(name)
    if target is None:
        known = ", ".join([*VARIANTS, *PEERS])
        raise KeyError(f"unknown filter {name!r}; known: {known}")
    module_name, cls_name = target.split(":")
    try:
        module = importlib.import_module(f"{__name__}.{module_name}")
    except ModuleNotFoundError as exc:
        if name in PEERS:
            raise ModuleNotFoundError(
                f"filter {name!r} needs the peer extra: pip install 'triax[peers]' ({exc})"
            ) from exc
        raise
    return getattr(module, cls_name)


def make_filter(name: str, rate_hz: float, params=None, **kwargs) -> AttitudeFilter:
    return filter_class(name)(rate_hz, params, **kwargs)
