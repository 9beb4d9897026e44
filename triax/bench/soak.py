"""``triax bench soak``: the pipeline at 1 kHz for minutes, every service's RSS, open files and
threads over time in one table — what grows, and by how much."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from triax.bench.common import interrupt_on_stop_signals
from triax.bench.pipeline import (
    PipelineRun,
    bench_pipeline,
    format_pipeline,
    public,
    report_failure,
)

Series = list[tuple[float, float]]


def _at(series: Series, t: float):
    """The last value sampled at or before ``t`` (the first if none was)."""
    best = series[0][1]
    for ts, v in series:
        if ts > t:
            break
        best = v
    return best


def soak_rows(series: dict[str, tuple[Series, Series, Series]], columns: int = 6
              ) -> tuple[list[float], dict[str, list[tuple[float, int, int]]]]:
    """Per service, (RSS MB, fds, threads) at ``columns`` times evenly from the end of the
    warm-up (the first minute, at most a tenth of the run: services still loading their
    kernels and filling their buffers) to the last sample, in minutes since the first, from
    the series a pipeline run sampled."""
    starts = [s[0][0][0] for s in series.values() if s[0]]
    ends = [s[0][-1][0] for s in series.values() if s[0]]
    if not starts:
        return [], {}
    first, t1 = min(starts), max(ends)
    t0 = first + min(60.0, 0.1 * (t1 - first))
    times = [t0 + (t1 - t0) * k / max(1, columns - 1) for k in range(columns)]
    rows = {}
    for name, (rss, fds, threads) in series.items():
        if not (rss and fds and threads):
            continue
        rows[name] = [(_at(rss, t), int(_at(fds, t)), int(_at(threads, t))) for t in times]
    return [(t - first) / 60 for t in times], rows


def format_soak(minutes: list[float], rows: dict[str, list[tuple[float, int, int]]]) -> str:
    head = f"{'service':22s}" + "".join(f"{f't={m:.1f} min':>18s}" for m in minutes) + \
        f"{'RSS change':>12s}"
    lines = ["RSS MB / open fds / threads per service over the run", "", head]
    for name, cells in rows.items():
        first, last = cells[0][0], cells[-1][0]
        change = (last - first) / first * 100 if first else 0.0
        lines.append(f"{name:22s}" + "".join(f"{f'{r:.0f} / {f} / {t}':>18s}"
                                             for r, f, t in cells) + f"{change:+11.1f}%")
    return "\n".join(lines)


def cmd_bench_soak(args: argparse.Namespace) -> int:
    interrupt_on_stop_signals()
    lines: list[str] = []
    load = os.getloadavg()
    print(f"triax bench soak: {args.minutes:g} min at {args.rate:g} Hz; load average "
          f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores", flush=True)
    run = PipelineRun(rate_hz=args.rate, duration_s=args.minutes * 60.0, log=lines.append,
                      rss_period_s=args.every, variants=args.variants)
    try:
        result = bench_pipeline(run)
    except (RuntimeError, TimeoutError) as exc:
        return report_failure("soak", exc, lines)
    print(format_pipeline(result))
    print()
    minutes, rows = soak_rows({name: (p.rss, p.fds, p.threads)
                               for name, p in result["_procs"].items()}, args.columns)
    print(format_soak(minutes, rows))
    if args.json:
        out = public(result)
        out["soak"] = {"minutes": minutes, "rows": rows}
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0
