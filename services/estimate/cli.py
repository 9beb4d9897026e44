"""Verbs of the estimation service: ``triax estimate``, ``triax bench filters``."""

from __future__ import annotations

import argparse
import json
import sys

from triax.runner import serve, setup_logging

ESTIMATE_DESCRIPTION = """\
Run one attitude filter on the rig's IMU stream (triax/<rig>/imu) and publish one estimate per
input sample on triax/<rig>/attitude/<variant> (with the input's seq and timestamps, the
parameters' hash, a gap flag and the processing latency); health once a second on
triax/<rig>/health/estimate-<variant>. One process per variant.

dt comes from the device timestamps (the first sample uses 1/--rate), so gaps and rate changes
are integrated with the real interval; a jump in seq sets gap=true on the estimate.
"""


def register(sub) -> None:
    from triax.bus import add_bus_arguments

    est = sub.add_parser(
        "estimate",
        help="one filter variant on the live IMU stream → attitude estimates on the bus",
        description=ESTIMATE_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    est.add_argument("--variant", required=True,
                     help="filter name: gauss_newton, madgwick, ekf_quaternion, ekf_dcm, "
                     "ekf_dcm_ext, eskf, or a peer (vqf, fusion, ahrs_madgwick; needs "
                     "triax[peers])")
    est.add_argument("--rig", default="rig1", help="rig id (the <rig> in the keys; default "
                     "rig1, as triax ingest)")
    est.add_argument("--rate", type=float, default=100.0,
                     help="nominal sample rate, Hz: the filter's construction rate and the dt "
                     "of the first sample (default 100)")
    est.add_argument("--params", metavar="FILE", help="parameters of the variant, JSON or "
                     "TOML (.toml): a flat table of its Params fields, or a table named after "
                     "the variant (as triax tune -o writes)")
    est.add_argument("--param", action="append", metavar="NAME=VALUE", default=[],
                     help="one parameter (repeatable; overrides --params)")
    est.add_argument("--no-mag", action="store_true",
                     help="ignore the magnetometer (6D: yaw from the gyro only)")
    est.add_argument("--mag-delay-s", type=float, default=None, metavar="S",
                     help="the magnetometer lags the gyro by S seconds: the filter rotates each "
                     "magnetometer sample forward by the gyro over S (its parameter "
                     "mag_delay_s; our variants only; at most 0.1)")
    est.add_argument("--filter-state", action="store_true",
                     help="also publish the filter's state (gyro bias, innovation norms, "
                     "disturbance flags) on triax/<rig>/filter_state/<variant>")
    est.add_argument("--filter-state-hz", type=float, default=10.0, metavar="HZ",
                     help="at most this many filter_state messages a second (default 10)")
    est.add_argument("--log-level", default="info", help="logging level (default info)")
    add_bus_arguments(est)
    est.set_defaults(func=_estimate, check=check_estimate)

    bench = sub.add_parser(
        "bench",
        help="benchmarks that print tables",
        description="Benchmarks. Timings are medians on a shared machine: compare ratios.",
    )
    what = bench.add_subparsers(dest="bench_target", metavar="TARGET", required=True)
    filters = what.add_parser(
        "filters",
        help="µs per sample of every variant's run() and µs per update() call, beside vqf",
        description="Cost of every variant: run() on a synthetic BROAD-sized input (µs per "
        "sample) and a single update() call from Python (µs), each with vqf measured in the "
        "same run (needs pip install 'triax[peers]') and the ratio to it: its C++ updateBatch "
        "for run(), its Python update() + getQuat9D() for update(); repeats are interleaved "
        "across filters and the medians shown, with the CPU and the load average. Also run() "
        "on 10⁶ samples: seconds and peak memory.",
    )
    filters.add_argument("--filters", default="all", help="all or a comma list of variants")
    filters.add_argument("--samples", type=int, default=60_000,
                         help="input length (≥ 1000; default 60000)")
    filters.add_argument("--repeats", type=int, default=7,
                         help="interleaved repeats; the median is shown (default 7)")
    filters.add_argument("--big", type=int, default=1_000_000, metavar="N",
                         help="also time run() on N samples and its peak memory (0: skip)")
    filters.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    filters.add_argument("--params", action="append", default=[], metavar="FILE",
                         help="run these variants on these parameters, not their defaults: a "
                         "JSON/TOML file of tables named after variants (what triax tune -o "
                         "writes; e.g. docs/bench/budget_off.toml, ekf_dcm_ext without its "
                         "error budget); repeatable, later files win")
    filters.set_defaults(func=_bench_filters)

    startup = what.add_parser(
        "startup",
        help="seconds to start: triax --help, a usage error, and triax up to estimating",
        description="Start-up times: triax --help, a mistyped verb and triax estimate --help "
        "(fresh processes, the median of --runs), then triax up on ports of its own until "
        "every estimator of the compose file has published an estimate (warm: the compiled "
        "filters cached); with --cold also from an empty numba cache (NUMBA_CACHE_DIR a new "
        "folder), counting the compile progress lines. Prints the load average before.",
    )
    startup.add_argument("--runs", type=int, default=5,
                         help="runs of each command line (default 5)")
    startup.add_argument("--up-runs", type=int, default=1, help="warm triax up runs (default 1)")
    startup.add_argument("--cold", action="store_true",
                         help="also one triax up from an empty numba cache (minutes)")
    startup.add_argument("--timeout", type=float, default=600.0,
                         help="seconds a triax up may take to estimate (default 600)")
    startup.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    startup.set_defaults(func=_bench_startup)

    from triax.bench import register as register_pipeline_benches

    register_pipeline_benches(what)  # pipeline, replay: the whole system, not one filter


def _bench_filters(args: argparse.Namespace) -> int:
    from . import VARIANTS
    from .bench import bench_filters, format_table

    names = list(VARIANTS) if args.filters == "all" else args.filters.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        print(f"triax bench: unknown variant(s) {', '.join(unknown)}; "
              f"known: {', '.join(VARIANTS)}", file=sys.stderr)
        return 2
    if args.samples < 1000 or args.repeats < 1:
        print("triax bench: --samples must be ≥ 1000 and --repeats ≥ 1", file=sys.stderr)
        return 2
    from .params_file import variant_tables

    params: dict = {}
    try:
        for path in args.params:
            for name, fields in variant_tables(path).items():
                params[name] = {**params.get(name, {}), **fields}
    except ValueError as exc:
        print(f"triax bench: {exc}", file=sys.stderr)
        return 2
    result = bench_filters(names, n=args.samples, repeats=args.repeats, big_n=args.big,
                           progress=lambda text: print(f"triax bench: {text}", file=sys.stderr,
                                                       flush=True), params=params)
    print(format_table(result))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return 0


def _bench_startup(args: argparse.Namespace) -> int:
    from triax.bench_startup import bench_startup, format_table

    if args.runs < 1 or args.up_runs < 0:
        print("triax bench: --runs must be ≥ 1 and --up-runs ≥ 0", file=sys.stderr)
        return 2
    result = bench_startup(runs=args.runs, up_runs=args.up_runs, cold=args.cold,
                           timeout_s=args.timeout)
    print(format_table(result))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return 0


def check_estimate(args: argparse.Namespace) -> str | None:
    """What is wrong with ``triax estimate``'s inputs before it starts, or None: the rate, the
    variant (installed?) and its parameters (the filter is built once, not run)."""
    from pydantic import ValidationError

    from . import VARIANTS, filter_class, make_filter
    from .service import load_params

    if not args.rate > 0:
        return "--rate must be positive"
    try:
        filter_class(args.variant)
    except KeyError as exc:
        return str(exc.args[0]) if exc.args else str(exc)
    except ImportError as exc:
        return str(exc)
    try:
        params = load_params(args.variant, args.params, args.param)
    except (OSError, ValueError) as exc:
        return f"parameters: {exc}"
    if args.mag_delay_s is not None and args.variant not in VARIANTS:
        return (f"--mag-delay-s: {args.variant} is a peer; only our variants compensate the "
                "magnetometer delay live")
    if not args.filter_state_hz > 0:
        return "--filter-state-hz must be positive"
    params = _with_mag_delay(args, params)
    try:
        make_filter(args.variant, args.rate, params or None, frame="NED")
    except (ValidationError, ValueError, TypeError, ImportError) as exc:
        return f"cannot build {args.variant}: {exc}"
    return None


def _with_mag_delay(args: argparse.Namespace, params: dict) -> dict:
    """``--mag-delay-s`` as the filter parameter ``mag_delay_s``."""
    from .params_file import with_mag_delay

    return params if args.mag_delay_s is None else with_mag_delay(params, args.mag_delay_s)


def compile_filter(variant: str, who: str = "triax estimate") -> None:
    """Compile the variant's kernels now (or load them: a warm start says nothing), saying what
    is compiled and how far it is, one line per step — a cold start takes tens of seconds."""
    from . import VARIANTS

    if variant in VARIANTS:
        VARIANTS[variant].compile(lambda text: print(f"{who}: {text}", file=sys.stderr,
                                                     flush=True))


def _estimate(args: argparse.Namespace) -> int:
    from triax.bus import BusSettings, open_bus

    from .service import EstimatorConfig, EstimatorService, load_params

    setup_logging(args.log_level)
    problem = check_estimate(args)
    if problem:
        print(f"triax estimate: error: {problem}", file=sys.stderr)
        return 2
    params = _with_mag_delay(args, load_params(args.variant, args.params, args.param))
    compile_filter(args.variant)
    cfg = EstimatorConfig(variant=args.variant, rig=args.rig, rate_hz=args.rate,
                          params=params, use_mag=not args.no_mag,
                          filter_state_hz=args.filter_state_hz if args.filter_state else 0.0)
    bus = open_bus(BusSettings.from_args(args, produces=True))
    service = EstimatorService(cfg, bus)
    serve(service, bus, f"triax estimate: {args.variant} ({service.core.params_hash}) on "
          f"triax/{args.rig}/imu → triax/{args.rig}/attitude/{args.variant}")
    return 0
