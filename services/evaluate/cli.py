"""``triax evaluate``: score filters on recorded trials with ground truth."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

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
    p.add_argument("--json", metavar="OUT", default=None, help="write the results as JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _error(msg: str) -> int:
    print(f"triax evaluate: error: {msg}", file=sys.stderr)
    return 2


def run(args) -> int:
    from .datasets import DatasetError, load_broad_dir, load_repoimu_dir
    from .offline import evaluate, format_report, resolve_filters, to_jsonable

    data_dir = Path(args.data_dir)
    if not data_dir.is_dir():
        return _error(f"data directory not found: {data_dir}")
    skipped: list[str] = []
    try:
        filters = resolve_filters(args.filters, skipped)
    except KeyError as exc:
        return _error(str(exc.args[0]) if exc.args else str(exc))
    except ImportError as exc:
        return _error(str(exc))
    for note in skipped:
        print(f"triax evaluate: note: skipping variant {note}", file=sys.stderr)
    try:
        if args.format == "broad":
            names = args.trials.split(",") if args.trials else None
            trials = load_broad_dir(data_dir, names)
        else:
            trials = load_repoimu_dir(data_dir)
            if args.trials:
                wanted = set(args.trials.split(","))
                trials = [t for t in trials if t.name in wanted]
                if not trials:
                    return _error(f"no trial named {sorted(wanted)} in {data_dir}")
    except (DatasetError, FileNotFoundError) as exc:
        return _error(str(exc))
    result = evaluate(trials, filters, align=args.align, wrap_rule=args.wrap_rule,
                      progress=None if not args.quiet else False, log=sys.stderr)
    sys.stdout.write(format_report(result))
    if args.json:
        out = Path(args.json)
        try:
            out.write_text(json.dumps(to_jsonable(result), indent=1) + "\n")
        except OSError as exc:
            return _error(f"cannot write {out}: {exc}")
        print(f"wrote {out}", file=sys.stderr)
    return 0
