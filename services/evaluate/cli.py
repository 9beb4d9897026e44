"""``triax evaluate`` (offline, recorded trials) and ``triax evaluator`` (live, on the bus)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from triax.runner import serve, setup_logging

DESCRIPTION = """\
Run attitude filters over recorded trials and score them against the reference.

Metrics (RMSE in degrees over the scored samples: the trial's movement phase where reference
and estimate are finite), as defined by BROAD (Laidig et al., Data 6(7), 2021), with
q_err = q_est ⊗ q_ref⁻¹ in the ENU earth frame:
  total        rotation angle of q_err
  heading      2·atan(|z/w|) of q_err (error about the vertical)
  inclination  2·acos(√(w²+z²)) of q_err (tilt error)
and the thesis's Euler errors: roll/pitch/yaw (Z-Y-X, NED), differences wrapped into
[−180°, 180°) (--wrap-rule zero: an error caused by the ±180° wrap counts as 0).
'nan_outputs' counts estimate samples that are not finite (left out of the RMSE).

Formats:
  broad    a directory of BROAD trials (.hdf5 / .mat; trials.json gives the groups)
  repoimu  a directory of RepoIMU .csv files (';'-separated, 2 header lines, 100 Hz); the Vicon
           reference frame is unknown, so use --align

Filters: 'all' = our variants (those that import), 'peers' = vqf, fusion, ahrs_madgwick, or a
comma-separated list of names. Peers need the extra: pip install 'triax[peers]'.
"""

EPILOG = """\
examples:
  triax evaluate ../shared/data/broad --filters madgwick,vqf
  triax evaluate ../shared/data/broad --filters all,vqf --mag-delay-s 0.014
  triax evaluate ../shared/data/broad --filters all,peers --json results.json
  triax evaluate RepoIMU/ --format repoimu --align
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="score filters on recorded trials (BROAD, RepoIMU) against ground truth",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("data_dir", metavar="DATA_DIR", help="directory of trials")
    p.add_argument("--format", choices=("broad", "repoimu"), default="broad",
                   help="trial format (default: broad)")
    p.add_argument("--filters", default="all",
                   help="'all' (our variants), 'peers', or names a,b,... (default: all)")
    p.add_argument("--trials", default=None, metavar="NAMES",
                   help="only these trials (comma-separated file names without suffix)")
    p.add_argument("--align", action="store_true",
                   help="estimate and remove constant reference-frame (q_E) and mounting (q_S) "
                   "rotations per trial and filter before scoring")
    p.add_argument("--wrap-rule", choices=("wrap", "zero"), default="wrap",
                   help="Euler errors: wrap into [-180°, 180°) (default) or count ±180° wrap "
                   "errors as 0 (the thesis's rule)")
    p.add_argument("--mag-delay-s", type=float, default=0.0, metavar="S",
                   help="the magnetometer lags the gyro by S seconds: every filter gets it "
                   "compensated (our variants at their input, parameter mag_delay_s; peers on "
                   "the data before they see it); default 0 = off, at most 0.1")
    p.add_argument("--json", metavar="OUT", default=None, help="write the results as JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    _register_live(subparsers)


LIVE_DESCRIPTION = """\
Score every attitude variant on the bus (triax/<rig>/attitude/*) against the reference
(triax/<rig>/reference), live. Estimates are joined with the reference by sequence number
(estimate input_seq = reference seq; --join t_device: by device timestamp), never by arrival
time; unmatched entries expire after --max-lag seconds of device time (estimates count as
n_missing). Per variant: RMS of roll/pitch/yaw (Z-Y-X, NED, wrapped) and BROAD's total/heading/
inclination errors (ENU), over the run and over the last --window seconds, published as
EvaluationStats on triax/<rig>/eval/<variant> at --publish-hz; health once a second on
triax/<rig>/health/evaluator. The metrics are the offline evaluator's (metrics.py).

--align: the first --align-window seconds of each variant are not scored but used to estimate
the constant reference-frame and mounting rotations (align.py, as offline --align); then those
samples and all later ones are scored after alignment.
"""


def _register_live(subparsers) -> None:
    from triax.bus import add_bus_arguments

    p = subparsers.add_parser(
        "evaluator",
        help="live: score every attitude variant on the bus against the reference",
        description=LIVE_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--rig", default="rig1", help="rig id (default rig1, as triax ingest)")
    p.add_argument("--window", type=float, default=10.0, metavar="S",
                   help="sliding window length, s of device time (default 10)")
    p.add_argument("--publish-hz", type=float, default=4.0,
                   help="EvaluationStats per variant per second (default 4)")
    p.add_argument("--align", action="store_true",
                   help="estimate the constant reference-frame and mounting rotations over the "
                   "first --align-window seconds and score after alignment")
    p.add_argument("--align-window", type=float, default=10.0, metavar="S",
                   help="initial alignment window, s of device time (default 10)")
    p.add_argument("--max-lag", type=float, default=2.0, metavar="S",
                   help="an estimate or reference waits at most this long (device time) for "
                   "its partner (default 2)")
    p.add_argument("--join", choices=("seq", "t_device"), default="seq",
                   help="join key: the IMU seq (default) or the device timestamp")
    p.add_argument("--wrap-rule", choices=("wrap", "zero"), default="wrap",
                   help="Euler errors, as triax evaluate --wrap-rule")
    p.add_argument("--declination", type=float, default=0.0, metavar="DEG",
                   help="the site's magnetic declination, degrees east (default 0): added to "
                   "every estimate's heading before scoring (the filters' north is magnetic, "
                   "the reference's true); triax up passes the simulated site's 3°")
    p.add_argument("--variants", default=None, metavar="NAMES",
                   help="only these variants (comma-separated; default: every one on the bus)")
    p.add_argument("--log-level", default="info", help="logging level (default info)")
    add_bus_arguments(p)
    p.set_defaults(func=run_live, check=check_live)


def check_live(args) -> str | None:
    """What is wrong with ``triax evaluator``'s inputs before it starts, or None."""
    if not (args.window > 0 and args.publish_hz > 0 and args.align_window > 0
            and args.max_lag > 0):
        return "--window, --publish-hz, --align-window and --max-lag must be positive"
    if not -180.0 <= args.declination <= 180.0:
        return "--declination must be within ±180°"
    return None


def run_live(args) -> int:
    from triax.bus import BusSettings, open_bus

    from .live import EvaluatorConfig, EvaluatorService

    setup_logging(args.log_level)
    problem = check_live(args)
    if problem:
        print(f"triax evaluator: error: {problem}", file=sys.stderr)
        return 2
    variants = tuple(v for v in (args.variants or "").split(",") if v) or None
    cfg = EvaluatorConfig(rig=args.rig, window_s=args.window, publish_hz=args.publish_hz,
                          align=args.align, align_window_s=args.align_window,
                          max_lag_s=args.max_lag, join=args.join, wrap_rule=args.wrap_rule,
                          declination_deg=args.declination, variants=variants)
    bus = open_bus(BusSettings.from_args(args))
    try:
        service = EvaluatorService(cfg, bus)
    except Exception:
        bus.close()
        raise
    serve(service, bus, f"triax evaluator: triax/{args.rig}/attitude/* vs triax/{args.rig}/"
          f"reference → triax/{args.rig}/eval/<variant>")
    return 0


def _error(msg: str) -> int:
    print(f"triax evaluate: error: {msg}", file=sys.stderr)
    return 2


def run(args) -> int:
    from triax.services.estimate.kernels import MAX_MAG_DELAY_S

    from triax.datasets import DatasetError, load_broad_dir, load_repoimu_dir

    from .offline import evaluate, format_report, resolve_filters, to_jsonable

    data_dir = Path(args.data_dir)
    if data_dir.is_file():
        return _error(f"{data_dir} is a file; DATA_DIR is the directory of trials (to score "
                      f"this one: triax evaluate {data_dir.parent} --trials {data_dir.stem})")
    if not data_dir.is_dir():
        return _error(f"data directory not found: {data_dir}")
    if not 0.0 <= args.mag_delay_s <= MAX_MAG_DELAY_S:
        return _error(f"--mag-delay-s must be within [0, {MAX_MAG_DELAY_S}] s")
    skipped: list[str] = []
    try:
        filters = resolve_filters(args.filters, skipped)
    except KeyError as exc:
        return _error(str(exc.args[0]) if exc.args else str(exc))
    except ImportError as exc:
        return _error(str(exc))
    for note in skipped:
        print(f"triax evaluate: note: skipping variant {note}", file=sys.stderr)
    bad: dict[str, str] = {}
    try:
        if args.format == "broad":
            names = args.trials.split(",") if args.trials else None
            trials = load_broad_dir(data_dir, names, skipped=bad)
        else:
            trials = load_repoimu_dir(data_dir, skipped=bad)
            if args.trials:
                wanted = set(args.trials.split(","))
                trials = [t for t in trials if t.name in wanted]
                bad = {k: v for k, v in bad.items() if k in wanted}
                if not trials and not bad:
                    return _error(f"no trial named {sorted(wanted)} in {data_dir}")
    except (DatasetError, FileNotFoundError) as exc:
        return _error(str(exc))
    for reason in bad.values():
        print(f"triax evaluate: skipping a trial: {reason}", file=sys.stderr)
    if not trials:
        return _error(f"none of the {len(bad)} trials in {data_dir} could be read")
    result = evaluate(trials, filters, align=args.align, wrap_rule=args.wrap_rule,
                      progress=None if not args.quiet else False, log=sys.stderr,
                      mag_delay_s=args.mag_delay_s)
    result["skipped_trials"] = dict(bad)
    sys.stdout.write(format_report(result))
    if args.json:
        out = Path(args.json)
        try:
            out.write_text(json.dumps(to_jsonable(result), indent=1) + "\n")
        except OSError as exc:
            return _error(f"cannot write {out}: {exc}")
        print(f"wrote {out}", file=sys.stderr)
    if bad:
        print(f"triax evaluate: {len(bad)} of {len(bad) + len(trials)} trials could not be "
              f"read and are not in the results: {', '.join(sorted(bad))}", file=sys.stderr)
        return 1
    return 0
