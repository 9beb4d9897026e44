"""``triax bench pipeline``, ``replay``, ``ingest`` and ``codec``: the system measured, one job
per module — :mod:`~triax.bench.pipeline` (the live pipeline end to end),
:mod:`~triax.bench.replay` (a recording at max speed), :mod:`~triax.bench.ingest` (ingest
alone), :mod:`~triax.bench.codec` (the Python per sample beyond the compiled filter), with
:mod:`~triax.bench.observer` (the subscriber that measures) and :mod:`~triax.bench.common`
(``/proc``, ports, verdicts); :mod:`~triax.bench.cli` their arguments. ``triax bench
filters`` (one filter) is :mod:`triax.services.estimate.bench`.
"""

from triax.bench.cli import register
from triax.bench.common import MAX_P99_MS, MIN_ACHIEVED, ProcStats, cpu_seconds, free_port, rss_mb
from triax.bench.ingest import bench_ingest
from triax.bench.observer import Observer, StreamStats, percentiles, recorder_row
from triax.bench.pipeline import (
    PipelineRun,
    bench_pipeline,
    format_pipeline,
    passes,
    public,
    rss_flatness,
    search_max_rate,
)
from triax.bench.replay import ReplayRun, bench_replay, format_replay, replay_source

__all__ = ["MAX_P99_MS", "MIN_ACHIEVED", "Observer", "PipelineRun", "ProcStats", "ReplayRun",
           "StreamStats", "bench_ingest", "bench_pipeline", "bench_replay", "cpu_seconds",
           "format_pipeline", "format_replay", "free_port", "passes", "percentiles", "public",
           "recorder_row", "register", "replay_source", "rss_flatness", "rss_mb",
           "search_max_rate"]
