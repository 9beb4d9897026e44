"""Parameter files: JSON or TOML tables of a variant's ``Params`` fields.

``{"eskf": {"gyro_noise_rad_rts": 0.001, …}, "madgwick": {…}}`` — one table per variant (what
``triax tune -o`` writes, with its provenance under ``"tune"``), read by ``triax evaluate
--params`` and ``triax estimate --params``. ``triax estimate`` also takes a flat table of its one
variant's fields.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

#: Top-level keys that hold no parameters (``triax tune`` records its provenance there).
METADATA_KEYS = ("tune",)


def read_tables(path) -> dict:
    """The top-level table of a JSON (or ``.toml``) file; a clear ValueError otherwise."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from exc
    try:
        data = tomllib.loads(raw.decode()) if path.suffix == ".toml" else json.loads(raw)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid {'TOML' if path.suffix == '.toml' else 'JSON'} "
                         f"({exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a table of parameters")
    return data


def variant_tables(path) -> dict[str, dict]:
    """``{variant: params}`` of a file whose tables are named after variants; every table is
    checked against its variant's ``Params`` (unknown fields and bad values are errors)."""
    from . import PEERS, VARIANTS

    data = read_tables(path)
    out: dict[str, dict] = {}
    for key, table in data.items():
        if key in METADATA_KEYS:
            continue
        if key not in VARIANTS and key not in PEERS:
            known = ", ".join([*VARIANTS, *PEERS])
            raise ValueError(f"{path}: {key!r} is not a filter name (a file of tables named "
                             f"after variants is expected; known: {known})")
        if not isinstance(table, dict):
            raise ValueError(f"{path}: {key} must be a table of parameters")
        check(key, table, path)
        out[key] = dict(table)
    if not out:
        raise ValueError(f"{path}: no table named after a filter")
    return out


def check(variant: str, params: dict, path="") -> None:
    """Raise ValueError naming the file, the variant and the field for invalid parameters."""
    from pydantic import ValidationError

    from . import PEERS, filter_class

    cls = filter_class(variant)
    if variant in PEERS:
        unknown = sorted(set(params) - set(cls.defaults))
        if unknown:
            raise ValueError(f"{path}: {variant}: unknown parameters {unknown}")
        return
    try:
        cls.Params(**params)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise ValueError(f"{path}: {variant}: {problems}") from None


def with_mag_delay(params, mag_delay_s: float):
    """A variant's parameters (its ``Params``, a dict or None) with ``mag_delay_s`` set: how our
    variants compensate a magnetometer that lags the gyro (at their input)."""
    if params is None or isinstance(params, dict):
        return {**(params or {}), "mag_delay_s": mag_delay_s}
    return params.model_copy(update={"mag_delay_s": mag_delay_s})
