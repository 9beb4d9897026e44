"""``triax evaluate`` (offline, recorded trials), ``triax tune`` (one parameter set per variant,
cross-validated) and ``triax evaluator`` (live, on the bus)."""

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

Formats (docs/inputs.md):
  broad    a directory of BROAD trials (.hdf5 / .mat; trials.json gives the groups)
  repoimu  a directory of RepoIMU .csv files (';'-separated, 2 header lines, 100 Hz); the Vicon
           reference frame is unknown, so use --align
  rosbag2  a ROS 2 bag (its folder, or a .mcap / .db3 file): --imu-topic, --mag-topic,
           --reference-topic [--reference-frame CHILD]; ROS's ENU/FLU frames made ours
  euroc    an ASL folder (EuRoC MAV, TUM-VI: DIR/mav0/...): no magnetometer, every filter runs
           6D: inclination is meaningful, heading only with --align
  csv      a CSV file: --columns t_s,gx,gy,gz,ax,ay,az,mx,my,mz,qw,qx,qy,qz (or a header
           line), units --gyr-unit/--acc-unit/--mag-unit, --reference-earth NED|ENU
  For these three PATH may also be a directory of recordings. Their reference is paired with
  each IMU sample at its time: slerped between the reference samples around it when both lie
  within --reference-tolerance (default 1.5 reference intervals); a sample without is not
  scored, and counted.

Filters: 'all' = our variants (those that import), 'peers' = vqf, fusion, ahrs_madgwick, or a
comma-separated list of names. Peers need the extra: pip install 'triax[peers]'.
"""

EPILOG = """\
examples:
  triax evaluate ../shared/data/broad --filters madgwick,vqf
  triax evaluate ../shared/data/broad --filters all,vqf --mag-delay-s 0.014
  triax evaluate ../shared/data/broad --filters all,peers --json results.json
  triax evaluate RepoIMU/ --format repoimu --align
  triax evaluate run_bag/ --format rosbag2 --imu-topic /imu/data --mag-topic /imu/mag \\
      --reference-topic /vicon/imu/pose --filters all,vqf
  triax evaluate MH_01_easy/ --format euroc --filters all,vqf --align
  triax evaluate log.csv --format csv --columns t_ms,ax,ay,az,gx,gy,gz,qw,qx,qy,qz
"""

#: The formats read by triax.readers (one recording per trial, its reference paired by time).
RECORDING_FORMATS = ("rosbag2", "euroc", "csv")
FORMATS = ("broad", "repoimu", *RECORDING_FORMATS)


def _sim_suite_args(p) -> None:
    p.add_argument("--sim-suite", type=int, default=0, metavar="N",
                   help="instead of DATA_DIR: N simulated recordings with ground truth (every "
                   "error model × motion profile × magnetic disturbance in turn, 100–1000 Hz; "
                   "docs/evaluation.md says how they are made), cached under ~/.cache/triax")
    p.add_argument("--sim-seed", type=int, default=0, metavar="S",
                   help="the sim suite's seed (default 0): the same N and S, the same suite")


def _nees_arg(p) -> None:
    p.add_argument("--nees", action="store_true",
                   help="also the consistency of the Kalman variants' covariances against the "
                   "truth (NEES of tilt and heading; NIS of the accelerometer; with "
                   "--sim-suite, a_e too), Bar-Shalom's 95 %% band test (services/evaluate/"
                   "consistency.py) over the recordings and per group of the accuracy tables, "
                   "and each recording's own NEES / n with the most overconfident "
                   "recordings named. The truth is the sim suite's, or the recordings' "
                   "reference as scored (not aligned): its own error counts against the "
                   "filter")
    p.add_argument("--nees-datasheet", action="store_true",
                   help="with --nees and --sim-suite: set ekf_dcm's and ekf_dcm_ext's error "
                   "budget (budget_*: the sensor errors their covariance allows for, and the "
                   "sensors' noise densities it takes in place of the filter's tuned "
                   "variances) per recording from its chip's error model, as its datasheet "
                   "would give it, and from its platform (no white angular acceleration; "
                   "for ekf_dcm_ext the platform's zero-DC external acceleration, for ekf_dcm "
                   "a vehicle's sustained acceleration), over their defaults and --params "
                   "(sim_suite.datasheet_budget)")


def _sim_suite(args, names=None):
    """The sim suite's recordings with their truth (:class:`.sim_suite.SimTrial`; ``--trials``
    selects by name), or None without --sim-suite."""
    if not getattr(args, "sim_suite", 0):
        return None
    if args.sim_suite < 0:
        raise ValueError("--sim-suite must be positive")
    from .sim_suite import load_suite_with_truth

    quiet = getattr(args, "quiet", False) or not sys.stderr.isatty()
    sims = load_suite_with_truth(args.sim_suite, args.sim_seed, log=None if quiet else (
        lambda m: print(f"\r{m[:90]:<90}", end="", file=sys.stderr, flush=True)))
    if not quiet:
        print(file=sys.stderr)
    if names:
        wanted = set(names)
        missing = wanted - {s.trial.name for s in sims}
        if missing:
            raise FileNotFoundError(f"no sim-suite recording named {sorted(missing)}")
        sims = [s for s in sims if s.trial.name in wanted]
    return sims


def _sim_trials(args, names=None):
    """The sim suite's trials (``--trials`` selects by name), or None without --sim-suite."""
    sims = _sim_suite(args, names)
    return None if sims is None else [s.trial for s in sims]


def _consistency(args, filters, trials, sims, params, result) -> str:
    """``--nees``: the Kalman variants' verdicts, against the sim suite's truth (``sims``, the
    recordings ``trials`` came from) or the trials' reference; into ``result["consistency"]``,
    and as text."""
    from . import consistency as C

    kalman = [f for f in filters if f in C.CHECKS]
    if sims is not None:
        runs = [C.from_sim(s, args.nees_datasheet) for s in sims]
        against = "on the sim suite"
    else:
        runs = [C.from_reference(t) for t in trials]
        against = "against the recordings' reference"
    if args.mag_delay_s:  # as the scored run had it (our variants compensate at their input)
        from triax.services.estimate.params_file import with_mag_delay

        params = {v: with_mag_delay(params.get(v), args.mag_delay_s) for v in kalman}
    result["consistency"] = C.suite_consistency(kalman, runs, params)
    return C.format_consistency(result["consistency"], against)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="score filters against ground truth: BROAD, RepoIMU, ROS 2 bags, EuRoC, CSV",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("data_dir", metavar="DATA_DIR", nargs="?", default=None,
                   help="directory of trials; rosbag2, euroc, csv: a recording or a directory "
                   "of them (or --sim-suite N instead)")
    p.add_argument("--format", choices=FORMATS, default="broad",
                   help="trial format (default: broad)")
    _sim_suite_args(p)
    _nees_arg(p)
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
    p.add_argument("--params", action="append", default=[], metavar="FILE",
                   help="parameters: a JSON/TOML file of tables named after filters (what "
                   "triax tune -o writes); repeatable, later files win")
    p.add_argument("--mag-delay-s", type=float, default=0.0, metavar="S",
                   help="the magnetometer lags the gyro by S seconds: every filter gets it "
                   "compensated (our variants at their input, parameter mag_delay_s; peers on "
                   "the data before they see it); default 0 = off, at most 0.1")
    p.add_argument("--motion", action="store_true",
                   help="also each trial's external acceleration, read off the reference (RMS, "
                   "mean, and the Gauss–Markov σ_e and τ that ekf_dcm_ext's a_e model takes), "
                   "and its magnetometer's heading error (the field's azimuth in the "
                   "reference's frame about its mean: RMS, Gauss–Markov σ_m and τ_m), and "
                   "the zero-DC model of the acceleration the claim may take instead (σ and "
                   "f₀, with their medians per motion group: budget_ext_acc_g, "
                   "budget_ext_acc_hz); services/evaluate/motion.py")
    p.add_argument("--json", metavar="OUT", default=None, help="write the results as JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_recording_arguments(p)
    p.set_defaults(func=run)
    _register_tune(subparsers)
    _register_live(subparsers)


TUNE_DESCRIPTION = """\
Search one common parameter set for a filter variant (as BROAD's "TAGP": the same parameters for
every trial) that minimises the mean total RMSE over the trials, and cross-validate it.

The search is a deterministic pattern search (seeded) over the variant's search space — a
small table per variant in services/evaluate/tune.py (field, range, log or linear) — starting
from the variant's defaults (or --params). Each evaluation runs the compiled filter over every
trial on --jobs threads.

Cross-validation: the trials are dealt into --folds K folds (disturbed and undisturbed spread
evenly; no trial in two folds), or with --folds family one fold per motion family (the trials
of one family — BROAD's slow rotation, fast translation with breaks, stationary magnet, … from
trials.json; a simulated motion profile — held out together: leave-one-family-out); the search
runs again on the other folds, from the same start, and is scored on the held fold. The
cross-validated figure (every trial scored by parameters fitted without it) beside the
in-sample one shows how much of the gain is overfitting; family-CV also how much of it holds for
a kind of motion the fit never saw. --folds 5,family reports both. Cost: about --budget × (1 +
the number of folds of every scheme) evaluations. A fitted value on an end of its range is
marked "at the top (bottom) of its range": the best may lie beyond it.

-o writes the parameters fitted on all trials, as a file triax evaluate --params and
triax estimate --params read: {"<variant>": {...all fields...}, "tune": {...provenance...}}.
"""

TUNE_EPILOG = """\
example:
  triax tune --filter madgwick ../shared/data/broad --folds 5 --budget 60 -o madgwick.json
  triax tune --filter eskf ../shared/data/broad --folds 5,family --budget 120
  triax evaluate ../shared/data/broad --filters madgwick --params madgwick.json
"""


def add_recording_arguments(p) -> None:
    from triax.readers import add_arguments

    add_arguments(p)


def _register_tune(subparsers) -> None:
    import os

    p = subparsers.add_parser(
        "tune", help="search one parameter set for a variant over recorded trials, "
        "cross-validated", description=TUNE_DESCRIPTION, epilog=TUNE_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--filter", required=True, metavar="NAME", help="the variant to tune")
    p.add_argument("data_dirs", nargs="*", metavar="DATA_DIR",
                   help="directories of trials (rosbag2, euroc, csv: recordings too; or "
                   "--sim-suite N)")
    p.add_argument("--format", choices=FORMATS, default="broad",
                   help="trial format (default: broad)")
    _sim_suite_args(p)
    p.add_argument("--trials", default=None, metavar="NAMES",
                   help="only these trials (comma-separated names)")
    p.add_argument("--folds", default="5", metavar="K|family",
                   help="cross-validation: K folds, 'family' (leave one motion family out), or "
                   "both as '5,family' (default 5; 0 = no cross-validation)")
    p.add_argument("--fix", default="", metavar="FIELDS",
                   help="comma-separated fields of the search space held at their start "
                   "value (--params, else the default) instead of searched: e.g. values "
                   "measured rather than fitted (triax evaluate --motion)")
    p.add_argument("--budget", type=int, default=150, metavar="N",
                   help="evaluations per search (default 150)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="J",
                   help="threads running trials (default: all cores)")
    p.add_argument("--seed", type=int, default=0, help="seed of folds and search (default 0)")
    p.add_argument("--align", action="store_true", help="score after alignment, as triax "
                   "evaluate --align (for references in an unknown frame)")
    p.add_argument("--params", metavar="FILE", default=None,
                   help="start from these parameters (a file as -o writes) instead of the "
                   "defaults; fields outside the search space keep these values")
    p.add_argument("-o", "--out", metavar="PARAMS.json", default=None,
                   help="write the fitted parameters here")
    p.add_argument("--json", metavar="REPORT.json", default=None,
                   help="write the whole report (per trial, per fold) as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_recording_arguments(p)
    p.set_defaults(func=run_tune)


def load_recordings(args, path, names=None):
    """The scorable trials of a recording format at ``path`` and, by name, why the others are
    not; every trial's notes (what reading did: skipped lines, pairing) go to stderr."""
    from triax.readers import load_recordings as load
    from triax.readers import options_from_args

    bad: dict[str, str] = {}
    trials = load(args.format, path, options_from_args(args), names, skipped=bad)
    scorable = []
    for t in trials:
        for note in t.notes + ([t.pairing.describe()] if t.pairing else []):
            print(_wrap_note(f"{t.name}: {note}"), file=sys.stderr)
        why = unscorable(t)
        if why:
            bad[t.name] = why
        else:
            scorable.append(t)
    return scorable, bad


def unscorable(trial) -> str | None:
    """Why a recording's trial cannot be scored (no reference, none paired), or None."""
    if trial.pairing is None:
        return (f"{trial.source}: cannot score, no reference ("
                + "; ".join(n for n in trial.notes if "reference" in n or "truth" in n)
                + "); triax import still converts it")
    if trial.pairing.paired < 3:
        return f"{trial.source}: cannot score, {trial.pairing.describe()}"
    return None


def _wrap_note(text: str) -> str:
    import textwrap

    return textwrap.fill(text, 100, subsequent_indent="    ", break_on_hyphens=False,
                         break_long_words=False)


def recordings_summary(trials, align: bool) -> str:
    """The text report's preface for recordings: each trial's pairing, and what the metrics
    mean where there was no magnetometer."""
    lines = [_wrap_note(f"{t.name}: {t.pairing.describe()}") for t in trials if t.pairing]
    six = [t.name for t in trials if t.mag is None]
    if six:
        which = "every trial" if len(six) == len(trials) else ", ".join(six)
        lines.append(_wrap_note(
            f"No magnetometer in {which}: every filter ran 6D (gyro + accelerometer). "
            "Meaningful: incl., roll, pitch. heading, total and yaw hold each filter's arbitrary "
            "start heading and its drift: " + (
                "--align removed the constant offset, they show the drift." if align else
                "give --align to score them (it removes the constant offset).")))
    return "\n".join(lines) + "\n\n" if lines else ""


def _load_trials(args, data_dirs):
    from triax.datasets import load_broad_dir, load_repoimu_dir

    trials = _sim_trials(args) or []
    if not trials and not data_dirs:
        raise FileNotFoundError("give DATA_DIR or --sim-suite N")
    for d in data_dirs:
        if args.format in RECORDING_FORMATS:
            got, bad = load_recordings(args, d)
            for why in bad.values():
                print(f"triax tune: skipping a trial: {why}", file=sys.stderr)
            trials += got
            continue
        if not Path(d).is_dir():
            raise FileNotFoundError(f"data directory not found: {d}")
        if args.format == "broad":
            trials += load_broad_dir(d)
        else:
            trials += load_repoimu_dir(d)
    if args.trials:
        wanted = set(args.trials.split(","))
        missing = wanted - {t.name for t in trials}
        if missing:
            raise FileNotFoundError(f"no trial named {sorted(missing)}")
        trials = [t for t in trials if t.name in wanted]
    return trials


def run_tune(args) -> int:
    import shlex

    from triax.services.estimate import VARIANTS, filter_class
    from triax.services.estimate.params_file import variant_tables

    from triax.datasets import DatasetError

    from .offline import to_jsonable
    from .tune import SPACES, fold_indices, format_report, parse_folds, searched, tune

    def error(msg: str) -> int:
        print(f"triax tune: error: {msg}", file=sys.stderr)
        return 2

    if args.filter not in VARIANTS:
        return error(f"unknown variant {args.filter!r}; known: {', '.join(VARIANTS)}")
    if args.filter not in SPACES:
        return error(f"no search space for {args.filter!r}; tunable: {', '.join(SPACES)}")
    if args.budget < 1 or args.jobs < 1:
        return error("--budget and --jobs must be at least 1")
    try:
        filter_class(args.filter)
        base = variant_tables(args.params).get(args.filter, {}) if args.params else {}
        trials = _load_trials(args, args.data_dirs)
        folds = parse_folds(args.folds)
        fixed = [f for f in args.fix.split(",") if f]
        searched(args.filter, fixed)
        for spec in folds:
            if spec != "family" and not 2 <= spec <= len(trials):
                return error(f"--folds must be 0, 'family' or between 2 and the number of "
                             f"trials ({len(trials)})")
            fold_indices(trials, spec, args.seed)
    except (DatasetError, FileNotFoundError, ValueError, ImportError) as exc:
        return error(str(exc))
    report = tune(args.filter, trials, folds=folds, budget=args.budget, jobs=args.jobs,
                  seed=args.seed, align=args.align, base=base, log=sys.stderr,
                  progress=not args.quiet and sys.stderr.isatty(), fixed=fixed)
    command = "triax " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv else ""
    report["command"] = command
    sys.stdout.write(format_report(report))
    if args.out:
        full = filter_class(args.filter).Params(**{**base, **report["params"]})
        meta = {"command": command, "trials": report["trials"],
                "in_sample_total_deg": report["in_sample"]["mean"]["total_rmse_deg"],
                "searched": [d["name"] for d in report["search"]["dims"]],
                "fixed": report["search"]["fixed"],
                "at_bounds": report["search"]["at_bounds"],
                "budget": args.budget, "seed": args.seed, "folds": args.folds}
        if "cross_validated" in report:
            meta["cross_validated_total_deg"] = \
                report["cross_validated"]["mean"]["total_rmse_deg"]
            for name, cv in report["cross_validations"].items():
                meta[f"cv_{name}_total_deg"] = cv["mean"]["total_rmse_deg"]
        doc = {args.filter: full.model_dump(mode="json"), "tune": meta}
        try:
            Path(args.out).write_text(json.dumps(to_jsonable(doc), indent=1) + "\n")
        except OSError as exc:
            return error(f"cannot write {args.out}: {exc}")
        print(f"wrote {args.out}", file=sys.stderr)
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(to_jsonable(report), indent=1) + "\n")
        except OSError as exc:
            return error(f"cannot write {args.json}: {exc}")
    return 0


LIVE_DESCRIPTION = """\
Score every attitude variant on the bus (triax/<rig>/attitude/*) against the reference
(triax/<rig>/reference), live. Estimates are joined with the reference by sequence number
(estimate input_seq = reference seq; --join t_device: by device timestamp), never by arrival
time; unmatched entries expire after --max-lag seconds of device time (estimates count as
n_missing). Per variant: RMS of roll/pitch/yaw (Z-Y-X, NED, wrapped) and BROAD's total/heading/
inclination errors (ENU), over the run and over the last --window seconds, published as
EvaluationStats on triax/<rig>/eval/<variant> at --publish-hz; the scored pairs themselves
(each estimate as scored, its reference, their Euler errors) on triax/<rig>/error/<variant>,
thinned to about --error-hz: what the dashboard and Foxglove show; health once a second on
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
    p.add_argument("--error-hz", type=float, default=50.0, metavar="HZ",
                   help="the per-sample error stream (triax/<rig>/error/<variant>) thinned to "
                   "about this many pairs a second, the same seqs for every variant (default "
                   "50; 0: none)")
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
    if not 0 <= args.error_hz <= 10_000:
        return "--error-hz must be between 0 and 10000"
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
                          declination_deg=args.declination, variants=variants,
                          error_hz=args.error_hz)
    bus = open_bus(BusSettings.from_args(args, produces=True))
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

    data_dir = Path(args.data_dir) if args.data_dir else None
    if (data_dir is None) == (not args.sim_suite):
        return _error("give DATA_DIR or --sim-suite N (not both)")
    if args.nees_datasheet and not (args.nees and args.sim_suite):
        return _error("--nees-datasheet needs --nees and --sim-suite (the chips it knows)")
    if data_dir is None or args.format in RECORDING_FORMATS:
        pass  # the suite, or a file or a directory: the reader says what it needs
    elif data_dir.is_file():
        return _error(f"{data_dir} is a file; DATA_DIR is the directory of trials (to score "
                      f"this one: triax evaluate {data_dir.parent} --trials {data_dir.stem})")
    if data_dir is not None and not data_dir.is_dir():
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
    params: dict = {}
    try:
        from triax.services.estimate.params_file import variant_tables

        for path in args.params:
            params.update(variant_tables(path))
    except ValueError as exc:
        return _error(str(exc))
    unused = sorted(set(params) - set(filters))
    if unused:
        print(f"triax evaluate: note: parameters for {', '.join(unused)} unused (not in "
              "--filters)", file=sys.stderr)
    bad: dict[str, str] = {}
    sims = None
    try:
        if args.sim_suite:
            sims = _sim_suite(args, args.trials.split(",") if args.trials else None)
            trials = [s.trial for s in sims]
        elif args.format in RECORDING_FORMATS:
            trials, bad = load_recordings(args, data_dir,
                                          args.trials.split(",") if args.trials else None)
        elif args.format == "broad":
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
    except (DatasetError, FileNotFoundError, ValueError) as exc:
        return _error(str(exc))
    for reason in bad.values():
        print(f"triax evaluate: skipping a trial: {reason}", file=sys.stderr)
    if not trials:
        return _error(f"none of the {len(bad)} trials in {data_dir} could be "
                      + ("read or scored" if args.format in RECORDING_FORMATS else "read"))
    result = evaluate(trials, filters, align=args.align, wrap_rule=args.wrap_rule,
                      params=params, progress=None if not args.quiet else False, log=sys.stderr,
                      mag_delay_s=args.mag_delay_s)
    result["skipped_trials"] = dict(bad)
    if params:
        result["settings"]["params"] = {k: v for k, v in params.items() if k in filters}
    if args.format in RECORDING_FORMATS:
        result["recordings"] = {t.name: {"source": t.source, "notes": t.notes, "pairing":
                                         t.pairing.as_dict() if t.pairing else None,
                                         "magnetometer": t.mag is not None} for t in trials}
        sys.stdout.write(recordings_summary(trials, args.align))
    sys.stdout.write(format_report(result))
    if args.motion:
        from .motion import format_motion, trial_motion

        result["motion"] = {t.name: trial_motion(t) for t in trials}
        sys.stdout.write("\n" + format_motion(result["motion"],
                                               {t.name: list(t.groups) for t in trials}))
    if args.nees:
        sys.stdout.write("\n" + _consistency(args, filters, trials, sims, params, result))
    if args.json:
        out = Path(args.json)
        try:
            out.write_text(json.dumps(to_jsonable(result), indent=1) + "\n")
        except OSError as exc:
            return _error(f"cannot write {out}: {exc}")
        print(f"wrote {out}", file=sys.stderr)
    if bad:
        how = "read or scored" if args.format in RECORDING_FORMATS else "read"
        print(f"triax evaluate: {len(bad)} of {len(bad) + len(trials)} trials could not be "
              f"{how} and are not in the results: {', '.join(sorted(bad))}", file=sys.stderr)
        return 1
    return 0
