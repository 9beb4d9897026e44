"""Verbs of the recording tools: ``triax record``, ``triax inspect``, ``triax report``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from triax.runner import serve, setup_logging


def _size(text: str) -> int:
    """``1000``, ``64k``, ``10M``, ``1G`` (binary multiples)."""
    t = text.strip().lower().rstrip("b")
    mult = {"k": 1 << 10, "m": 1 << 20, "g": 1 << 30}.get(t[-1:], 1)
    try:
        value = int(float(t[:-1] if mult > 1 else t) * mult)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a size: {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError("size must be positive")
    return value


def _positive(text: str) -> float:
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError("must be positive")
    return v


def check_record(args) -> str | None:
    """What is wrong with ``triax record``'s inputs before it starts, or None."""
    from triax.recording import writable_dir_error

    return writable_dir_error(args.out)


def cmd_record(args) -> int:
    from triax.bus import BusSettings, open_bus

    from .recorder import RecorderConfig, RecorderService

    setup_logging(args.log_level)
    problem = check_record(args)
    if problem:
        print(f"triax record: {problem} (--out)", file=sys.stderr)
        return 2
    cfg = RecorderConfig(out_dir=Path(args.out), rig=args.rig, prefix=args.prefix,
                         max_bytes=args.max_bytes, max_seconds=args.max_seconds,
                         chunk_size=args.chunk_size, compression=args.compression,
                         flush_s=args.flush_seconds, derived=not args.no_foxglove)
    bus = open_bus(BusSettings.from_args(args))
    service = RecorderService(cfg, bus)
    serve(service, bus, f"triax record: triax/** → {cfg.out_dir}")
    print(f"triax record: {service.summary()}", file=sys.stderr)
    for f in [*service.log.files, *service.calibration_files]:
        print(f)
    return 1 if service.core.failed or service.core.counters["write_errors"] else 0


def cmd_inspect(args) -> int:
    from triax.recording import inputs, warn

    from .inspect_mcap import format_summary, inspect_log

    paths, rc = inputs("inspect", args.files)
    summaries = []
    for path in paths:
        summary, reader = inspect_log(path)
        if reader.damaged:
            rc = max(rc, 1)
        if args.json:
            summaries.append(summary)
            warn("inspect", path, reader)
            if reader.truncated:
                print(f"triax inspect: {path} is truncated ({reader.error}); read up to its "
                      "last complete chunk", file=sys.stderr)
        else:
            print(format_summary(path, summary, reader))
    if args.json and summaries:
        print(json.dumps(summaries if len(args.files) > 1 else summaries[0], indent=2))
    return rc


def cmd_report(args) -> int:
    from triax.recording import inputs, warn

    from .report import make_report

    paths, rc = inputs("report", args.files)
    for path in paths:
        out = Path(args.out) if len(args.files) == 1 else Path(args.out) / path.stem
        readers: list = []
        results = make_report(path, out, declination_deg=args.declination, reader_out=readers)
        warn("report", path, readers[0])
        for name, m in results.items():
            print(f"{name}: {m['samples']} samples, total {m['total_rmse_deg']:.2f}°, roll "
                  f"{m['roll_rmse_deg']:.2f}° pitch {m['pitch_rmse_deg']:.2f}° yaw "
                  f"{m['yaw_rmse_deg']:.2f}°", file=sys.stderr)
        print(out / "report.md")
    return rc


def register(subparsers) -> None:
    from triax.bus import add_bus_arguments
    from triax.recording import COMPRESSIONS, DEFAULT_CHUNK_SIZE

    p = subparsers.add_parser(
        "record", help="record triax/** into MCAP files",
        description="Record everything on triax/** (one source per key: in a run, only its "
        "run's messages) into MCAP files in --out. Ctrl-C or SIGTERM finishes the file (exit "
        "0). --out must be writable (exit 2 otherwise); a write that fails later (disk full, "
        "read-only) closes the file at its last complete chunk, health says error, exit 1.")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--max-bytes", type=_size, default=None,
                   help="start a new file when the current one reaches this size (e.g. 100M)")
    p.add_argument("--max-seconds", type=_positive, default=None,
                   help="start a new file after this many seconds")
    p.add_argument("--chunk-size", type=_size, default=DEFAULT_CHUNK_SIZE,
                   help=f"MCAP chunk size (default {DEFAULT_CHUNK_SIZE // 1024}k): a kill loses "
                   "at most the open chunk")
    p.add_argument("--flush-seconds", type=_positive, default=1.0,
                   help="close the open chunk at least this often (default 1 s)")
    p.add_argument("--compression", choices=sorted(COMPRESSIONS), default="zstd",
                   help="chunk compression (default zstd)")
    p.add_argument("--no-foxglove", action="store_true",
                   help="do not write the derived /tf/… and /euler_deg/… channels")
    p.add_argument("--prefix", default="triax", help="file name prefix")
    p.add_argument("--rig", default="rig1", help="the <rig> of the recorder's health key")
    p.add_argument("--log-level", default="info", help="logging level (default info)")
    add_bus_arguments(p)
    p.set_defaults(func=cmd_record, check=check_record)

    p = subparsers.add_parser(
        "inspect", help="topics, counts, rates, gaps and damage of MCAP files",
        description="What each recording holds: topics, schemas, counts, rates, seq gaps. "
        "Every chunk's CRC is checked; a damaged chunk or record is listed (with the messages "
        "it cost) and the exit code is 1, as it is for a file that is not MCAP. A truncated "
        "file (a killed recorder's) is read up to its last complete chunk and is no error.")
    p.add_argument("files", nargs="+", metavar="FILE.mcap", help="recordings to inspect")
    p.add_argument("--json", action="store_true",
                   help="print the JSON summary (a list of them for several files)")
    p.set_defaults(func=cmd_inspect)

    p = subparsers.add_parser(
        "report", help="figures and RMS table from MCAP recordings",
        description="Figures and an RMS table per recording: each angle of every variant over "
        "the reference and their errors (as the thesis's figures), the error distribution "
        "(CDF) of every variant, and per-variant plots, in report.md. Damaged chunks are "
        "skipped with a warning (and noted in report.md); with several files each gets its own "
        "DIR/<file name>/.")
    p.add_argument("files", nargs="+", metavar="FILE.mcap", help="recordings to report on")
    p.add_argument("-o", "--out", required=True, metavar="DIR",
                   help="folder for the figures, report.md and report.json")
    p.add_argument("--declination", type=float, default=None, metavar="DEG",
                   help="the site's magnetic declination, degrees east, added to the "
                   "estimates' heading (default: what the run's evaluator used, else 0)")
    p.set_defaults(func=cmd_report)
