"""Verbs of the ingest package: ``triax ingest``, ``triax sim``, ``triax calibrate mag|lag``."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from triax.services.ingest.adis16405 import (
    ACCEL_SCALE_DATASHEET_MG,
    GYRO_SCALE_DPS_BY_RANGE,
    AdisScales,
)

from triax.runner import on_stop_signals, port_free_error, serve, setup_logging


def _scale_args(p: argparse.ArgumentParser) -> list:
    return [
        p.add_argument("--accel-scale-mg", type=float, default=ACCEL_SCALE_DATASHEET_MG,
                       help="accelerometer LSB in mg (datasheet 3.33, the thesis's table 10)"),
        p.add_argument("--gyro-range", type=int, default=300,
                       choices=sorted(GYRO_SCALE_DPS_BY_RANGE),
                       help="gyro dynamic range in °/s (sets the LSB: 0.05/0.025/0.0125 °/s)"),
    ]


def _scales(args) -> AdisScales:
    return AdisScales.for_range(args.gyro_range, args.accel_scale_mg)


def _interrupt() -> None:
    raise KeyboardInterrupt


# ---- ingest -------------------------------------------------------------------------------
MAG_CAL_MODES = ("auto", "off")


def _load_mag_cal(args):
    """``--mag-cal``: a self-calibrator (auto), None (off), or the file's calibration."""
    from triax.services.ingest.magcal import AutoCalibrator, MagCalibration

    if args.mag_cal in (None, "off"):
        return None
    if args.mag_cal == "auto":
        return _resumed(AutoCalibrator(), args)
    return MagCalibration.load(args.mag_cal)


def _resumed(auto, args):
    """A restarted ingest of a run starts from the fit the run's recorder saved
    (``$TRIAX_MAGCAL_DIR``, which triax up sets to its --out) instead of from scratch."""
    import os

    from triax.services.ingest.magcal import MagCalibration, run_calibration

    run_id = getattr(args, "run_id", None) or os.environ.get("TRIAX_RUN_ID", "")
    path = run_calibration(os.environ.get("TRIAX_MAGCAL_DIR"), args.rig, run_id)
    if path is not None:
        try:
            auto.resume(MagCalibration.load(path))
        except (OSError, ValueError, KeyError) as exc:
            print(f"triax ingest: not resuming the magnetometer calibration {path}: {exc}",
                  file=sys.stderr)
        else:
            print(f"triax ingest: magnetometer calibration of run {run_id} resumed from {path}",
                  file=sys.stderr)
    return auto


def check_ingest(args) -> str | None:
    """What is wrong with ``triax ingest``'s inputs before it starts, or None: the magnetometer
    calibration, and a --port that is a path must exist (``triax up`` checks this; ingest
    alone waits for a device to appear)."""
    from triax.services.ingest import formats
    from triax.services.ingest.formats.transport import is_network

    try:
        _load_mag_cal(args)
    except (OSError, ValueError, KeyError) as exc:
        return f"bad --mag-cal: {exc}"
    if not is_network(args.port) and not os.path.exists(args.port):
        return f"--port {args.port}: no such device"
    if not 0 <= args.batch_ms <= 1000:
        return "--batch-ms must be between 0 and 1000"
    check = getattr(formats.module(args.format), "check", None)
    return check(args) if check else None


def _format_options(args):
    """The --format's own options as its decoder takes them (None: it has none)."""
    from triax.services.ingest import formats

    make = getattr(formats.module(args.format), "options", None)
    return make(args) if make else None


def cmd_ingest(args) -> int:
    from triax.services.ingest.service import IngestConfig, IngestService

    from triax.bus import BusSettings, open_bus

    setup_logging(args.log_level)
    try:
        mag_cal = _load_mag_cal(args)
    except (OSError, ValueError, KeyError) as exc:
        print(f"triax ingest: bad --mag-cal: {exc}", file=sys.stderr)
        return 2
    from triax.services.ingest import formats

    check = getattr(formats.module(args.format), "check", None)  # (the port: it may appear)
    problem = check(args) if check else None
    if problem:
        print(f"triax ingest: {problem}", file=sys.stderr)
        return 2
    cfg = IngestConfig(port=args.port, baud=args.baud, rig=args.rig,
                       input_format=args.format, format_options=_format_options(args),
                       scales=_scales(args), mag_cal=mag_cal,
                       text_rate_hz=args.text_rate, backoff_max_s=args.backoff_max,
                       batch_s=args.batch_ms * 1e-3)
    bus = open_bus(BusSettings.from_args(args, produces=True))
    serve(IngestService(cfg, bus), bus, f"triax ingest: {args.port} → triax/{args.rig}/…")
    return 0


# ---- sim ----------------------------------------------------------------------------------
def _speed(text: str) -> float | None:
    if text == "max":
        return None
    value = float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError("speed must be positive or 'max'")
    return value


def check_sim(args) -> str | None:
    """What is wrong with ``triax sim``'s inputs before it starts, or None."""
    if args.list:
        return None
    if not (args.pty or args.tcp is not None):
        return "one of --pty or --tcp is required (or --list)"
    if not (args.rate > 0 and args.duration > 0):
        return "--rate and --duration must be positive"
    if args.pty:
        folder = os.path.dirname(os.path.abspath(args.pty))
        if not os.path.isdir(folder):
            return f"--pty {args.pty}: no folder {folder}"
        return None
    return port_free_error(args.host, args.tcp, "--tcp")


def cmd_sim(args) -> int:
    from triax.services.ingest.sim import simulate
    from triax.services.ingest.sim_writer import PtySink, TcpSink, stream

    if args.list:
        from triax.services.ingest.sim import scenario_table

        print(scenario_table())
        return 0
    on_stop_signals(_interrupt)  # also when started with SIGINT ignored (`… &` in a script)
    problem = check_sim(args)
    if problem:
        print(f"triax sim: {problem}", file=sys.stderr)
        return 2
    result = simulate(args.scenario, args.rate, args.duration, args.seed, scales=_scales(args))
    if args.truth_out:
        result.save(args.truth_out)
    try:
        sink = PtySink(args.pty) if args.pty else TcpSink(args.tcp, args.host)
    except OSError as exc:
        print(f"triax sim: cannot open {args.pty or f'{args.host}:{args.tcp}'}: {exc}",
              file=sys.stderr)
        return 2
    try:
        print(sink.path if args.pty else f"socket://{sink.host}:{sink.port}", flush=True)
        print(f"triax sim: {args.scenario} {len(result)} samples at {args.rate:g} Hz on "
              f"{sink.describe()}", file=sys.stderr, flush=True)
        stream(result, sink, args.speed, log=lambda m: print(m, file=sys.stderr, flush=True))
    except KeyboardInterrupt:
        return 130
    finally:
        sink.close()
    return 0


# ---- calibrate mag ------------------------------------------------------------------------
def _load_mag_points(path: str) -> np.ndarray:
    if path.endswith(".npz"):
        with np.load(path) as data:
            return np.asarray(data["mag"], dtype=float)
    from triax.services.ingest.thesis_log import parse_line

    rows = []
    with open(path, "rb") as f:
        for line in f:
            parsed = parse_line(line)
            if parsed is not None:
                rows.append(parsed.mag_gauss)
            else:  # plain "mx my mz" (gauss) rows, e.g. a CSV export
                try:
                    vals = [float(v) for v in line.decode(errors="replace").replace(
                        ",", " ").split()]
                except ValueError:
                    continue
                if len(vals) == 3:
                    rows.append(vals)
    return np.array(rows, dtype=float).reshape(-1, 3)


def _live_mag_points(args) -> np.ndarray:
    from triax.schemas import ImuSample, keys
    from triax.schemas.imu import MISSING_MAG

    from triax.bus import BusSettings, open_bus

    points: list[tuple[float, float, float]] = []
    skipped = [0]

    def on_imu(msg: ImuSample) -> None:
        if msg.missing & MISSING_MAG:
            return  # not measured
        if msg.mag_calibrated:
            skipped[0] += 1
        else:
            points.append(msg.mag_gauss)

    with open_bus(BusSettings.from_args(args)) as bus:
        sub = bus.subscribe(ImuSample, keys.imu(args.rig), on_imu)
        print(f"triax calibrate mag: collecting {args.duration:g} s from triax/{args.rig}/imu "
              "— rotate the sensor through all orientations", file=sys.stderr, flush=True)
        time.sleep(args.duration)
        sub.close()
    if skipped[0]:
        print(f"triax calibrate mag: ignored {skipped[0]} already-calibrated samples (run "
              "ingest with --mag-cal off)", file=sys.stderr)
    return np.array(points, dtype=float).reshape(-1, 3)


def cmd_calibrate_mag(args) -> int:
    from triax.services.ingest.magcal import fit

    try:
        points = _live_mag_points(args) if args.live else _load_mag_points(args.input)
        cal = fit(points, args.field, offsets_only=args.offsets_only)
    except (OSError, ValueError, KeyError) as exc:
        print(f"triax calibrate mag: {exc}", file=sys.stderr)
        return 2
    cal.save(args.out)
    print(f"triax calibrate mag: {cal.n_points} points, offset {np.round(cal.offset_gauss, 4)} "
          f"G, field {cal.field_gauss:.4f} G, rms residual {cal.rms_residual_gauss * 1e3:.2f} "
          f"mG → {args.out}", file=sys.stderr)
    return 0


# ---- calibrate lag ------------------------------------------------------------------------
LAG_DESCRIPTION = """\
Estimate how long the magnetometer lags the gyro, from a recording: a BROAD trial (.hdf5/.mat),
a RepoIMU .csv or a triax .mcap recording (IMU samples, and the reference when it holds one).

Two methods, each a scan of candidate delays (whole samples, refined by a parabola):
  reference    with a reference attitude: the tilt-compensated magnetometer heading against the
               reference heading; its residual RMS is smallest at the right delay.
  consistency  without one: the magnetometer in the gyro's own strapdown frame is constant at
               the right delay (high-passed over --window s, on samples that turn).

Does the reference-free method work? Measured on the 15 BROAD trials here (285.7 Hz): the
reference scan gives 15.4-16.2 ms on 12 trials (8.8-12.3 ms on three slow ones whose curve is
flat); the consistency scan gives 12.2-12.9 ms on all 13 trials without an attached magnet,
within one sample (3.5 ms) of the reference, and the same at 100 Hz. It fails with a magnet
attached to the sensor (a body-fixed field turns with the gyro at every delay) and cannot see a
delay while the rotation rate is constant.

Each delay comes with its contrast: the scan's residual with no delay divided by its residual at
the delay found — how much better that delay explains the recording than none. On those BROAD
trials:
  >= 1.3       clear: the recording shows its delay (fast rotation and translation 1.3-3.3,
               tapping 1.3-1.4, a magnet beside the sensor 2.0)
  1.05 - 1.3   weak: slow motion; the delay is right to a few ms (slow rotation 1.06-1.14)
  < 1.05       not shown: the number means nothing (slow translation 1.03-1.05; an attached
               magnet 1.00, giving -49 ms); record faster, varied turns and run it again.
A clear delay goes to `triax estimate --mag-delay-s` (or `triax evaluate --mag-delay-s`).
"""


def cmd_calibrate_lag(args) -> int:
    import json

    from triax.services.ingest.lag import (
        CLEAR_CONTRAST,
        WEAK_CONTRAST,
        default_lags,
        scan_consistency,
        scan_reference,
    )

    from triax.datasets import DatasetError, load_any

    out = []
    for path in args.files:
        try:
            trial = load_any(path)
        except (DatasetError, FileNotFoundError, OSError) as exc:
            print(f"triax calibrate lag: {exc}", file=sys.stderr)
            return 2
        lags = default_lags(trial.rate_hz, args.max_lag_ms * 1e-3)
        row = {"file": str(path), "rate_hz": trial.rate_hz, "samples": len(trial)}
        has_ref = bool(np.isfinite(trial.quat_ref_enu).all(axis=1).sum() >= 10)
        scans = []
        try:
            if args.method in ("both", "reference") and has_ref:
                scans.append(scan_reference(trial.mag, trial.quat_ref_enu, trial.rate_hz,
                                            trial.movement, lags,
                                            vertical_known=trial.reference_frame_known))
            if args.method in ("both", "consistency"):
                scans.append(scan_consistency(trial.gyr, trial.mag, trial.rate_hz,
                                              trial.movement, lags, window_s=args.window))
        except ValueError as exc:
            print(f"triax calibrate lag: {path}: {exc}", file=sys.stderr)
            return 2
        if args.method == "reference" and not has_ref:
            print(f"triax calibrate lag: {path}: no reference attitude in this file",
                  file=sys.stderr)
            return 2
        for sc in scans:
            row[sc.method] = {"delay_s": sc.delay_s, "delay_samples": sc.delay_samples,
                              "contrast": sc.contrast, "verdict": sc.verdict,
                              "samples_used": sc.samples}
            print(f"{Path(path).name}: {sc.method:11s} {sc.delay_s * 1e3:7.2f} ms "
                  f"({sc.delay_samples:5.2f} samples at {trial.rate_hz:.1f} Hz), contrast "
                  f"{sc.contrast:.2f}: {sc.verdict}")
        out.append(row)
    for method in ("reference", "consistency"):
        rows = [r[method] for r in out if method in r]
        vals = [r["delay_s"] for r in rows if r["contrast"] >= WEAK_CONTRAST]
        if len(rows) > 1 and vals:
            unseen = len(rows) - len(vals)
            print(f"median {method}: {np.median(vals) * 1e3:.2f} ms over {len(vals)} files"
                  + (f" (left out: {unseen} that show no delay)" if unseen else ""))
    print(f"contrast: the residual with no delay / at the delay found: >= {CLEAR_CONTRAST} "
          f"clear, >= {WEAK_CONTRAST} weak, below it the recording does not show its delay "
          "(--help)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


def add_ingest_options(p: argparse.ArgumentParser, passthrough: bool = False) -> list:
    """Ingest's options besides --port, --rig, --mag-cal and the bus's: the input format and
    each format's own (the same on ``triax up``, which passes the ones given through;
    ``passthrough``: no defaults there, so only what was given goes to ingest). → the
    actions."""
    from triax.services.ingest import formats

    acts = [
        p.add_argument("--baud", type=int, default=115200,
                       help="serial baud rate (default 115200; ignored for sockets)"),
        p.add_argument("--format", choices=formats.names(), default=formats.DEFAULT,
                       help=f"the input format (default {formats.DEFAULT}) — "
                       f"{formats.help_text()}; docs/inputs.md"),
        p.add_argument("--text-rate", type=float, default=100.0,
                       help="sample rate assumed for thesis-text lines (they carry no time)"),
        p.add_argument("--backoff-max", type=float, default=2.0,
                       help="longest wait between reconnect attempts, s"),
        p.add_argument("--batch-ms", type=float, default=5.0, metavar="MS",
                       help="what was read goes out as soon as the port has nothing more "
                       "pending (one batch message per stream); under load, when more keeps "
                       "coming, a batch is held at most MS milliseconds (default 5); 0 "
                       "publishes every read at once"),
        *_scale_args(p),
    ]
    for name in formats.names():
        add = getattr(formats.module(name), "add_arguments", None)
        if add is not None:
            acts += add(p)
    if passthrough:
        for a in acts:
            a.default = argparse.SUPPRESS
    return acts


def ingest_passthrough(args, actions) -> list[str]:
    """The ingest options given on ``args`` (parsed with :func:`add_ingest_options`'s
    ``passthrough``) as command-line words for ``triax ingest``."""
    words: list[str] = []
    for a in actions:
        if not hasattr(args, a.dest):
            continue
        value = getattr(args, a.dest)
        if a.nargs == 0:  # a flag
            words += [a.option_strings[0]] if value else []
        else:
            words += [a.option_strings[0], str(value)]
    return words


def register(subparsers) -> None:
    from triax.services.ingest.sim import SCENARIOS

    from triax.bus import add_bus_arguments

    p = subparsers.add_parser(
        "ingest", help="serial/pty/socket/UDP input → Zenoh messages",
        description="Read a sensor's stream — the rig's frames (docs/wire-protocol.md), or "
        "your own IMU: CSV lines, MAVLink, VectorNav ASCII (--format, docs/inputs.md) — from a "
        "serial device, a pty, a socket or UDP and publish ImuSample (and, from the rig, "
        "EncoderSample and ReferenceAttitude; from a source with its own attitude filter, its "
        "estimate as variant 'board') on triax/<rig>/…; with --mag-cal, the magnetometer "
        "calibrated (its state on triax/<rig>/magcal). Input it cannot use is counted and "
        "skipped (health: bad_input and the format's counters). Reconnects when the port "
        "goes away; health once a second.")
    p.add_argument("--port", required=True,
                   help="device path, pty path, pyserial URL (socket://host:port), "
                   "udpin:HOST:PORT, udpout:HOST:PORT or tcp:HOST:PORT")
    p.add_argument("--rig", default="rig1", help="rig id (the <rig> in the keys)")
    p.add_argument("--mag-cal", metavar="auto|off|FILE", default="off",
                   help="magnetometer hard/soft-iron calibration: 'auto' fits it while the "
                   "sensor turns and applies it once the directions cover enough of the sphere "
                   "(triax up's default), 'off' sends the field raw (default), or a file from "
                   "`triax calibrate mag`")
    p.add_argument("--log-level", default="info", help="logging level (default info)")
    add_ingest_options(p)
    add_bus_arguments(p)
    p.set_defaults(func=cmd_ingest, check=check_ingest)

    p = subparsers.add_parser(
        "sim", help="virtual turntable rig writing frames to a pty/TCP",
        description="The thesis's turntable with an ADIS16405-like IMU (noise, biases, the "
        "thesis's uncalibrated hard iron), simulated: it streams the rig's frames on a pty or "
        "a TCP port. --list describes the scenarios (the thesis's TN2 tests).")
    p.add_argument("--list", action="store_true",
                   help="describe each scenario (axes, amplitudes, rates, the thesis's result) "
                   "and exit")
    p.add_argument("--scenario", default="TN2-S", choices=sorted(SCENARIOS),
                   help="the motion (default TN2-S; see --list)")
    p.add_argument("--rate", type=float, default=100.0, help="sample rate, Hz")
    p.add_argument("--duration", type=float, default=60.0, help="run length, s")
    p.add_argument("--speed", type=_speed, default=1.0, help="1 = real time, 'max' = as fast "
                   "as the reader takes it, or any factor")
    p.add_argument("--seed", type=int, default=0,
                   help="random seed of the sensor errors (default 0: reproducible)")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--pty", metavar="LINK", help="create a pty and symlink LINK to it")
    out.add_argument("--tcp", metavar="PORT", type=int, help="serve the stream on a TCP port")
    p.add_argument("--host", default="127.0.0.1", help="TCP address to listen on")
    p.add_argument("--truth-out", metavar="FILE.npz", help="write the simulated truth arrays")
    _scale_args(p)
    p.set_defaults(func=cmd_sim, check=check_sim)

    p = subparsers.add_parser(
        "calibrate", help="sensor calibration tools",
        description="Calibrate a sensor offline or from the bus (for `triax ingest --mag-cal "
        "auto`, ingest does it by itself while the sensor turns).")
    sub = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    m = sub.add_parser(
        "mag", help="hard/soft-iron (ellipsoid) magnetometer calibration",
        description="Fit the magnetometer's hard and soft iron (an ellipsoid) to recorded "
        "samples, or to triax/<rig>/imu while you turn the sensor (--live), and write the "
        "file `triax ingest --mag-cal FILE` applies.")
    src = m.add_mutually_exclusive_group(required=True)
    src.add_argument("--input", metavar="FILE", help="recording: sim --truth-out .npz, a "
                     "thesis text log, or rows of 'mx my mz' in gauss")
    src.add_argument("--live", action="store_true", help="collect from triax/<rig>/imu")
    m.add_argument("--rig", default="rig1", help="rig whose triax/<rig>/imu --live reads")
    m.add_argument("--duration", type=float, default=30.0, help="live collection time, s")
    m.add_argument("--field", type=float, default=None,
                   help="field magnitude to scale to, gauss (default: as fitted)")
    m.add_argument("--offsets-only", action="store_true",
                   help="fit hard-iron offsets only, as the thesis did")
    m.add_argument("--out", required=True, metavar="FILE.json",
                   help="where to write the calibration (for ingest --mag-cal FILE)")
    add_bus_arguments(m)
    m.set_defaults(func=cmd_calibrate_mag)

    lag = sub.add_parser("lag", help="magnetometer delay relative to the gyro, from a recording",
                         description=LAG_DESCRIPTION,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    lag.add_argument("files", nargs="+", metavar="RECORDING_OR_TRIAL",
                     help="BROAD .hdf5/.mat, RepoIMU .csv or triax .mcap")
    lag.add_argument("--method", choices=("both", "reference", "consistency"), default="both",
                     help="both (default; reference only when the file has one), or one")
    lag.add_argument("--max-lag-ms", type=float, default=50.0,
                     help="scan delays within ± this (ms, default 50)")
    lag.add_argument("--window", type=float, default=2.0, metavar="S",
                     help="high-pass window of the consistency method (s, default 2)")
    lag.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    lag.set_defaults(func=cmd_calibrate_lag)
