"""Verbs for logs going back in: ``triax replay FILE.mcap`` and ``triax import KIND PATH``."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path


def _speed(text: str) -> float | None:
    if text == "max":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError("speed must be a positive number or 'max'") from None
    if not value > 0:
        raise argparse.ArgumentTypeError("speed must be positive or 'max'")
    return value


def cmd_replay(args) -> int:
    from triax.services.ingest.replay import Replayer, replay_plan

    from triax.bus import BusSettings, open_bus
    from triax.recording import inputs, warn
    from triax.status import HealthWatch, wait_for_ends

    paths, rc = inputs("replay", args.files)
    if not paths:
        return rc
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    settings = BusSettings.from_args(args, produces=True)
    with open_bus(settings) as bus:
        # the consumers of this run say in their health what they took: listen from the start
        watch = HealthWatch(bus, "*", settings.run_id)
        replayer = Replayer(bus, speed=args.speed, rig=args.rig,
                            keep_host_time=args.keep_host_time, should_stop=stop.is_set,
                            sleep=lambda s: stop.wait(s), match_wait_s=args.wait)
        if args.wait > 0:
            stop.wait(args.wait)  # let the subscribers' declarations reach this session
        speed = "max" if args.speed is None else f"{args.speed:g}x"
        for path in paths:
            if stop.is_set():
                break
            print(f"triax replay: {path} at {speed}", file=sys.stderr, flush=True)
            readers: list = []
            invalid: dict[str, int] = {}
            before = dict(replayer.published)
            t0 = time.monotonic()
            n = replayer.run(replay_plan(path, reader_out=readers, invalid=invalid))
            el = time.monotonic() - t0
            for key, count in replayer.published.items():
                if count - before.get(key, 0):
                    print(f"  {key}: {count - before.get(key, 0)}", file=sys.stderr)
            print(f"triax replay: {n} messages in {el:.2f} s", file=sys.stderr)
            warn("replay", path, readers[0])
            for key, count in invalid.items():
                print(f"triax replay: warning: {path}: {count} messages on {key} fail their "
                      "schema; skipped", file=sys.stderr)
            if readers[0].truncated:
                print(f"triax replay: {path} is truncated ({readers[0].error}); replayed up to "
                      "its last complete chunk", file=sys.stderr)
        if not stop.is_set():
            rc = max(rc, _finish(replayer, watch, args, stop, wait_for_ends))
        watch.close()
        replayer.close()
    return 130 if stop.is_set() else rc


def _finish(replayer, watch, args, stop, wait_for_ends) -> int:
    """End every stream, then wait until each consumer has acknowledged all of it (or
    ``--timeout``); 1 when one lacks samples or did not answer."""
    t0 = time.monotonic()
    ends = replayer.end()
    report = wait_for_ends(watch, ends, args.timeout, stop=stop.is_set)
    el = time.monotonic() - t0
    if args.linger > 0 and not stop.is_set():
        stop.wait(args.linger)  # for subscribers that report no health
    lost = report.lost()
    if not report.taken:  # nobody listened: nothing happened, and that is not a success
        print("triax replay: no consumer reported taking these streams — nothing estimated, "
              "scored or recorded; start the pipeline first (triax up, and replay with its "
              "--run-id), or pass --allow-no-consumer", file=sys.stderr)
        return 0 if args.allow_no_consumer else 1
    if not lost:
        print(f"triax replay: every consumer has every sample ({el:.2f} s after the last): "
              f"{report.describe()}", file=sys.stderr)
        return 0
    for (consumer, stream), n in sorted(lost.items()):
        what = f"lacks {n} samples" if n is not None else \
            f"did not acknowledge the end within {args.timeout:g} s (loss unknown)"
        print(f"triax replay: {consumer} {what} of {stream}", file=sys.stderr)
    return 1


#: Import kinds read by triax.readers (a bag or ASL folder is a directory).
RECORDING_KINDS = ("rosbag2", "euroc", "csv")


def cmd_import(args) -> int:
    from triax.services.ingest import importer

    src = Path(args.path)
    if args.kind in RECORDING_KINDS:
        if not src.exists():
            print(f"triax import: not found: {src}", file=sys.stderr)
            return 2
    elif not src.is_file():
        print(f"triax import: no such file: {src}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(f"{src.stem}.mcap")
    if out.is_dir():
        out = out / f"{src.stem}.mcap"
    if out.resolve() == src.resolve():
        print(f"triax import: {out} is the input; give another -o", file=sys.stderr)
        return 2
    try:
        if args.kind in RECORDING_KINDS:
            topics = _import_recording(args, src, out)
        elif args.kind == "broad":
            topics = importer.import_broad(src, out, rig=args.rig, t0_ns=args.t0_ns,
                                           start=args.start, count=args.count)
        else:
            topics, counters = importer.import_thesis_log(src, out, rig=args.rig,
                                                          rate_hz=args.rate, t0_ns=args.t0_ns)
            if counters["rejected_lines"]:
                print(f"triax import: {counters['rejected_lines']} lines rejected",
                      file=sys.stderr)
    except (OSError, ValueError) as exc:  # DatasetError is a ValueError
        print(f"triax import: {exc}", file=sys.stderr)
        return 2
    for topic, count in topics.items():
        print(f"  {topic}: {count}", file=sys.stderr)
    print(f"triax import: wrote {out} ({sum(topics.values())} messages on {len(topics)} "
          f"topics)", file=sys.stderr)
    print(out)
    return 0


def _import_recording(args, src: Path, out: Path) -> dict[str, int]:
    """A bag, ASL folder or CSV file → MCAP; what reading did (skipped lines, pairing) on
    stderr."""
    import textwrap

    from triax.services.ingest import importer

    from triax.readers import options_from_args

    topics, trial = importer.import_recording(args.kind, src, out, options_from_args(args),
                                              rig=args.rig, t0_ns=args.t0_ns)
    lines = trial.notes + [trial.pairing.describe() if trial.pairing else
                           "no reference: the file has IMU samples only (replay runs the "
                           "estimators; nothing scores them)"]
    for line in lines:
        print(textwrap.fill(f"triax import: {line}", 100, subsequent_indent="    "),
              file=sys.stderr)
    return topics


def register(subparsers) -> None:
    from triax.bus import add_bus_arguments

    p = subparsers.add_parser(
        "replay", help="republish recordings' imu/encoder/reference",
        description="Republish the imu, encoder and reference streams of one or more "
        "recordings, one file after the other, in batches. Damaged chunks and messages that "
        "fail their schema are skipped with a warning. At the end every stream is ended "
        "(StreamEnd) and the replay waits until every consumer has acknowledged having all "
        "of it (docs/architecture.md, \"End of stream\").")
    p.add_argument("files", nargs="+", metavar="FILE.mcap", help="recordings to replay, in order")
    p.add_argument("--speed", type=_speed, default=1.0,
                   help="1 = recorded timing, N = N times faster, 'max' = as fast as the "
                   "subscribers take it (lossless)")
    p.add_argument("--rig", default=None, metavar="NAME",
                   help="republish under this rig id (default: the recorded one)")
    p.add_argument("--keep-host-time", action="store_true",
                   help="keep the recorded t_host_ns instead of the replay's host time")
    p.add_argument("--wait", type=float, default=1.0,
                   help="seconds to wait after joining the bus before publishing, and at "
                   "most this long for each stream's first subscriber before its first message "
                   "(a message put before Zenoh knows of a subscriber goes nowhere; default 1)")
    p.add_argument("--timeout", type=float, default=60.0, metavar="S",
                   help="after the last message, wait at most this long for every consumer "
                   "(every service whose health reports taking a replayed stream) to "
                   "acknowledge the end of each stream; a consumer that lacks samples or "
                   "does not answer is reported as loss, exit 1 (default 60)")
    p.add_argument("--linger", type=float, default=0.0, metavar="S",
                   help="then stay this much longer, for subscribers that report no health "
                   "(default 0)")
    p.add_argument("--allow-no-consumer", action="store_true",
                   help="exit 0 even when no consumer (estimator, evaluator, recorder) reported "
                   "taking the streams (default: exit 1 — nothing happened)")
    add_bus_arguments(p)
    p.set_defaults(func=cmd_replay)

    p = subparsers.add_parser("import", help="dataset or recording (BROAD, ROS 2 bag, EuRoC, "
                              "CSV) → MCAP",
                              description="Write a dataset file or recording as an MCAP "
                              "recording with the bus's schemas (so it replays through the "
                              "pipeline and the live evaluator scores it); prints the file it "
                              "wrote. A recording's reference is paired with the IMU samples by "
                              "time (slerp within --reference-tolerance) and written with their "
                              "seq. Formats and options: docs/inputs.md.",
                              epilog="examples:\n  triax import rosbag2 run_bag/ --imu-topic "
                              "/imu/data --mag-topic /imu/mag \\\n      --reference-topic "
                              "/mocap/pose -o run.mcap\n  triax replay run.mcap --speed max\n"
                              "  triax import euroc MH_01_easy/ -o mh01.mcap",
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("kind", choices=("broad", "thesis-log", *RECORDING_KINDS),
                   help="broad: a BROAD trial; thesis-log: the thesis's text log; rosbag2: a "
                   "ROS 2 bag (folder, .mcap or .db3); euroc: an ASL folder (EuRoC, TUM-VI); "
                   "csv: a CSV file with --columns or a header line")
    p.add_argument("path", metavar="PATH", help="BROAD .hdf5/.mat trial, thesis text log, bag, "
                   "ASL folder or CSV file")
    p.add_argument("-o", "--out", default=None, metavar="FILE.mcap|DIR",
                   help="the file to write, or a directory for <PATH name>.mcap (default: "
                   "<PATH name>.mcap here)")
    p.add_argument("--rig", default="rig1", help="rig id of the written keys (default rig1)")
    p.add_argument("--rate", type=float, default=100.0,
                   help="thesis-log sample rate, Hz (the lines carry no time)")
    p.add_argument("--t0-ns", type=int, default=None,
                   help="host time of the first sample, ns since the epoch (default: the "
                   "source file's mtime; a bag's or EuRoC folder's first stamp when it is a "
                   "wall-clock time)")
    p.add_argument("--start", type=int, default=0, help="BROAD: first sample to import")
    p.add_argument("--count", type=int, default=None, help="BROAD: number of samples")
    from triax.readers import add_arguments

    add_arguments(p)
    p.set_defaults(func=cmd_import)
