"""Verbs of the estimation service: ``triax bench filters``."""

from __future__ import annotations

import argparse
import json
import sys


def register(sub) -> None:
    bench = sub.add_parser(
        "bench",
        help="benchmarks that print tables",
        description="Benchmarks. Timings are best-of-N on a shared machine: compare ratios.",
    )
    what = bench.add_subparsers(dest="bench_target", metavar="TARGET", required=True)
    filters = what.add_parser(
        "filters",
        help="µs per sample of every variant's run() and µs per update() call, beside vqf",
        description="Cost of every variant: run() on a synthetic BROAD-sized input (µs per "
        "sample) and a single update() call from Python (µs), with vqf's C++ updateBatch "
        "measured in the same run (needs pip install 'triax[peers]') and the ratio to it.",
    )
    filters.add_argument("--filters", default="all", help="all or a comma list of variants")
    filters.add_argument("--samples", type=int, default=60_000, help="input length (≥ 50000)")
    filters.add_argument("--repeats", type=int, default=5, help="repeats; the best is kept")
    filters.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    filters.set_defaults(func=_bench_filters)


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
    result = bench_filters(names, n=args.samples, repeats=args.repeats)
    print(format_table(result))
    if args.json:
        out = {"filters": result["filters"], "peers": result["peers"],
               "samples": result["samples"], "rate_hz": result["rate_hz"]}
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return 0
