"""Key expressions — the one place they are spelled.

``triax/<rig>/imu``, ``triax/<rig>/encoder``, ``triax/<rig>/reference``, ``triax/<rig>/magcal``,
``triax/<rig>/attitude/<variant>``, ``triax/<rig>/eval/<variant>``,
``triax/<rig>/health/<service>``, ``triax/<rig>/filter_state/<variant>``,
``triax/<rig>/error/<variant>``. Use ``"*"`` for any rig/variant/service in a subscription.
Liveliness tokens (one per bus session, not data): ``triax/live/<session>``.
"""

from __future__ import annotations

import re
from typing import NamedTuple

PREFIX = "triax"
_PART = re.compile(r"^(\*|[A-Za-z0-9_.\-]+)$")
_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


def is_name(text: str) -> bool:
    """A rig, variant, service or run name: letters, digits, '_', '-', '.' (no wildcard)."""
    return bool(_NAME.match(text))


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


def magcal(rig: str) -> str:
    return f"{PREFIX}/{_part(rig, 'rig')}/magcal"


def attitude(rig: str, variant: str) -> str:
    return f"{PREFIX}/{_part(rig, 'rig')}/attitude/{_part(variant, 'variant')}"


def evaluation(rig: str, variant: str) -> str:
    return f"{PREFIX}/{_part(rig, 'rig')}/eval/{_part(variant, 'variant')}"


def error(rig: str, variant: str) -> str:
    """The evaluator's thinned per-sample error stream of a variant."""
    return f"{PREFIX}/{_part(rig, 'rig')}/error/{_part(variant, 'variant')}"


def health(rig: str, service: str) -> str:
    return f"{PREFIX}/{_part(rig, 'rig')}/health/{_part(service, 'service')}"


def filter_state(rig: str, variant: str) -> str:
    return f"{PREFIX}/{_part(rig, 'rig')}/filter_state/{_part(variant, 'variant')}"


def live(session: str) -> str:
    """The liveliness token of a bus session (``"*"``: every session's)."""
    return f"{PREFIX}/live/{_part(session, 'session')}"


#: Per-rig streams (``triax/<rig>/<kind>``) and per-variant/service ones
#: (``triax/<rig>/<kind>/<name>``), each with the SCHEMA_NAME it carries.
RIG_KINDS = {"imu": "triax.ImuSample", "encoder": "triax.EncoderSample",
             "reference": "triax.ReferenceAttitude", "magcal": "triax.MagCalibration"}
NAMED_KINDS = {"attitude": "triax.AttitudeEstimate", "error": "triax.AttitudeError",
               "eval": "triax.EvaluationStats",
               "health": "triax.ServiceHealth", "filter_state": "triax.FilterState"}
#: The data streams (batches in the wire codec, with stream ends).
DATA_KINDS = ("imu", "encoder", "reference", "attitude", "error")
#: Streams that replay republishes (sensor and reference, not attitude/eval/health).
REPLAY_KINDS = ("imu", "encoder", "reference")


class KeyParts(NamedTuple):
    rig: str
    kind: str
    name: str | None  #: the variant or service, for the per-name kinds


def parse(key: str) -> KeyParts | None:
    """The parts of a triax bus key, or None for anything that is not one."""
    parts = key.split("/")
    if len(parts) == 3 and parts[0] == PREFIX and parts[2] in RIG_KINDS:
        return KeyParts(parts[1], parts[2], None)
    if len(parts) == 4 and parts[0] == PREFIX and parts[2] in NAMED_KINDS:
        return KeyParts(parts[1], parts[2], parts[3])
    return None


def kind(key: str) -> str | None:
    """``"imu"``, ``"attitude"`` … for a bus key, None for anything else."""
    p = parse(key)
    return p.kind if p else None


def schema_name(key: str) -> str | None:
    """The SCHEMA_NAME a bus key carries, or None."""
    p = parse(key)
    if p is None:
        return None
    return RIG_KINDS.get(p.kind) or NAMED_KINDS.get(p.kind)


def stream(key: str) -> str | None:
    """The stream a data key names, as a health-counter name: ``imu``, ``encoder``,
    ``reference``, ``attitude.<variant>`` (None for any other key)."""
    p = parse(key)
    if p is None or p.kind not in DATA_KINDS:
        return None
    return p.kind if p.name is None else f"{p.kind}.{p.name}"


def rekey(key: str, rig: str) -> str:
    """The same key under another rig."""
    parts = key.split("/")
    parts[1] = _part(rig, "rig")
    return "/".join(parts)
