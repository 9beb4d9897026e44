"""Key expressions — the one place they are spelled.

``triax/<rig>/imu``, ``triax/<rig>/encoder``, ``triax/<rig>/reference``,
``triax/<rig>/attitude/<variant>``, ``triax/<rig>/eval/<variant>``,
``triax/<rig>/health/<service>``. Use ``"*"`` for any rig/variant/service in a subscription.
"""

from __future__ import annotations

import re

PREFIX = "triax"
_PART = re.compile(r"^(\*|[A-Za-z0-9_.\-]+)$")


def _part(name: str, what: str) -> str:
    if not _PART.match(name):
        raise ValueError(f"invalid {what} {name!r}: use letters, digits, '_', '-', '.' or '*'")
    return name


def imu(rig: str) -> str:
    return f"{PREFIX}/{_part(rig, 'rig')}/imu"


def encoder(rig: str) -> str:
    return f"{PREFIX}/{_part(rig, 'rig')}/encoder"


def reference(rig: str) -> str:
    return f"{PREFIX}/{_part(rig, 'rig')}/reference"


def attitude(rig: str, variant: str) -> str:
    return f"{PREFIX}/{_part(rig, 'rig')}/attitude/{_part(variant, 'variant')}"


def evaluation(rig: str, variant: str) -> str:
    return f"{PREFIX}/{_part(rig, 'rig')}/eval/{_part(variant, 'variant')}"


def health(rig: str, service: str) -> str:
    return f"{PREFIX}/{_part(rig, 'rig')}/health/{_part(service, 'service')}"
