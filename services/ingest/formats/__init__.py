"""Ingest's input formats: one module per format, one row per format in :data:`FORMATS`.

``triax ingest --format NAME`` (and ``triax up --format NAME``) reads the format whose row is
NAME. A format module provides:

- ``decoder(cfg: IngestConfig)`` → its decoder, a
  :class:`~triax.services.ingest.decoder.DecoderBase`: ``scan(bytes)`` → items found in what
  was read (in order), ``records(items, host_ns)`` → records (``host_ns``: when each item was
  read; :class:`~triax.services.ingest.protocol.ImuRecord`,
  :class:`~triax.services.ingest.protocol.EncoderRecord`,
  :class:`~triax.services.ingest.records.BoardAttitudeRecord`), ``feed(bytes)`` (both),
  ``reset_stream()`` (the port closed: what is still buffered), ``counters_dict()`` (its
  counters, ``bytes_in`` among them; published in ingest's health) and ``BAD_INPUT``, the names
  of the counters of input it counted and skipped (their sum is the health's ``bad_input``,
  ``triax status``'s "bad in"), and ``estimate_due`` (the board's estimate of the latest
  sample still to come: a reader that stops waits for it). Nothing a decoder is fed may raise.
- optionally ``add_arguments(parser)`` (its own options, in a group of ``triax ingest --help``),
  ``options(args)`` (those options as the object ``cfg.format_options`` holds; None: the
  defaults), ``check(args)`` (what is wrong with them, or None) and ``open(url, baud, timeout,
  decoder)`` (the port for a URL pyserial does not open, e.g. ``udpin:…``; default pyserial).

Modules are imported when used, so ``triax --help`` does not import pymavlink. Adding a format:
a module here, a row in :data:`FORMATS`, a section in docs/inputs.md; nothing after ingest
changes (its records are the ones above). ``columns`` is the column map shared by the live
CSV decoder and the offline CSV reader (:mod:`triax.readers.csvfile`).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import ModuleType


@dataclass(frozen=True)
class Format:
    name: str  #: the --format value
    module: str  #: its module in this package
    summary: str  #: one line for --help


FORMATS: dict[str, Format] = {f.name: f for f in (
    Format("binary", "binary", "the rig's framed binary protocol (docs/wire-protocol.md)"),
    Format("thesis-text", "thesis_text", "the thesis's text log lines"),
    Format("csv", "csv_lines", "text lines as Arduino sketches print them (--columns …)"),
    Format("mavlink", "mavlink", "a MAVLink flight controller (PX4, ArduPilot) on serial or "
           "UDP; its own attitude as variant 'board'"),
    Format("vectornav", "vectornav", "VectorNav ASCII $VNYMR/$VNQMR; its own attitude as "
           "variant 'board'"),
)}
DEFAULT = "binary"


def names() -> list[str]:
    return list(FORMATS)


def module(name: str) -> ModuleType:
    """The module of format ``name``; ValueError for an unknown one."""
    try:
        fmt = FORMATS[name]
    except KeyError:
        raise ValueError(f"unknown input format {name!r} (one of {', '.join(FORMATS)})") \
            from None
    return importlib.import_module(f"{__name__}.{fmt.module}")


def help_text() -> str:
    return "; ".join(f"{f.name}: {f.summary}" for f in FORMATS.values())
