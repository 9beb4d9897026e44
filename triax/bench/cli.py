"""The verbs under ``triax bench`` (besides ``filters``): their arguments."""

from __future__ import annotations

from triax.bench.codec import cmd_bench_codec
from triax.bench.common import MAX_P99_MS, rate_arg, variants_arg
from triax.bench.ingest import cmd_bench_ingest
from triax.bench.pipeline import cmd_bench_pipeline
from triax.bench.replay import cmd_bench_replay
from triax.bench.soak import cmd_bench_soak


def register(what) -> None:
    """``pipeline``, ``replay``, ``ingest`` and ``codec`` under ``triax bench``."""
    p = what.add_parser(
        "pipeline", help="the live pipeline on the simulated rig: loss, latency, CPU, memory",
        description="Run the pipeline as triax up would (router, simulated rig, ingest, the "
        "estimators, evaluator, recorder, dashboard) on ports, a rig name and a run id of its "
        "own, the rig streaming --rate × --duration samples. Prints per stream sent / "
        "received / lost and the latency from ingest's host timestamp to its arrival at a "
        "subscriber (the recorder's row: to its receipt, from its MCAP file), CPU % and peak "
        "RSS per service over the data window, the deepest queue and longest queue wait "
        "each service's health reported, and the rate the rig reached. --rate max "
        "searches the highest rate that is lossless with the rig at ≥ 99 % of nominal and "
        f"p99 ingest→estimate < {MAX_P99_MS:g} ms for every variant.")
    p.add_argument("--rate", type=rate_arg, default=1000.0, metavar="HZ|max",
                   help="the rig's sample rate (default 1000), or 'max'")
    p.add_argument("--duration", type=float, default=30.0, metavar="S",
                   help="seconds of data (default 30; per trial with --rate max)")
    p.add_argument("--variants", type=variants_arg, default=None, metavar="all|a,b",
                   help="estimators to run (default all: the compose file's estimators)")
    p.add_argument("--no-record", action="store_true", help="without the recorder")
    p.add_argument("--no-dashboard", action="store_true", help="without the dashboard")
    p.add_argument("--scenario", default="TN2-XYZ", help="the simulated rig's scenario")
    p.add_argument("--batch-ms", type=float, default=5.0, metavar="MS",
                   help="ingest's --batch-ms: under load a batch is held at most MS ms (it "
                   "goes out as soon as the port has nothing pending; default 5, as triax up)")
    p.add_argument("--start-rate", type=float, default=500.0,
                   help="--rate max: the first rate tried (default 500)")
    p.add_argument("--max-p99-ms", type=float, default=MAX_P99_MS, metavar="MS",
                   help=f"--rate max: the p99 ingest→estimate a passing rate stays under "
                   f"(default {MAX_P99_MS:g}; 'inf': lossless and the rig at ≥ 99 %% only)")
    p.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="show the services' output while running")
    p.set_defaults(func=cmd_bench_pipeline)

    p = what.add_parser(
        "soak", help="the pipeline for minutes: RSS, open files and threads per service",
        description="Run the pipeline as bench pipeline does (every service, the recorder "
        "included) at --rate for --minutes, sampling every service's RSS, open file "
        "descriptors and threads from /proc every --every seconds; prints the pipeline's "
        "table (loss, latency, CPU) and one table of the three per service at --columns "
        "times from start to end, with the RSS change. The bench's own observer keeps every "
        "latency (8 bytes per sample and stream), so its row grows by design.")
    p.add_argument("--minutes", type=float, default=30.0, help="minutes of data (default 30)")
    p.add_argument("--rate", type=float, default=1000.0, metavar="HZ",
                   help="the rig's sample rate (default 1000)")
    p.add_argument("--every", type=float, default=5.0, metavar="S",
                   help="seconds between samples of /proc (default 5)")
    p.add_argument("--columns", type=int, default=6, help="times shown (default 6)")
    p.add_argument("--variants", type=variants_arg, default=None, metavar="all|a,b",
                   help="estimators to run (default all: the compose file's estimators)")
    p.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    p.set_defaults(func=cmd_bench_soak)

    p = what.add_parser(
        "replay", help="a recording at max speed through the estimators and the recorder",
        description="Replay a recording (--file) or a BROAD trial (--broad, imported first) "
        "at max speed through the compose file's estimators and the recorder, as triax up "
        "runs them, on ports, a rig name and a run id of its own; the replay ends its streams "
        "and waits for every consumer's acknowledgement. Prints per run the samples, the "
        "seconds from the first message to the last acknowledgement, samples/s, and whether "
        "every sample was estimated by every variant and recorded (exit 1 if not).")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--file", metavar="F.mcap", help="a recording")
    src.add_argument("--broad", metavar="TRIAL",
                     help="a BROAD trial: its file name or its start (e.g. 01), in "
                     "$TRIAX_BROAD_DIR")
    p.add_argument("--variants", type=variants_arg, default=None, metavar="all|a,b",
                   help="estimators to run (default all: the compose file's estimators)")
    p.add_argument("--runs", type=int, default=1, help="runs, each on a fresh pipeline")
    p.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="show the services' output while running")
    p.set_defaults(func=cmd_bench_replay)

    p = what.add_parser(
        "ingest", help="ingest alone: the simulated rig at max speed over TCP and a pty",
        description="triax sim --speed max → triax ingest (both as processes) → a subscriber "
        "here that counts the IMU samples; prints samples/s from the first to the last, per "
        "transport (exit 1 if any sample is missing).")
    p.add_argument("--transport", nargs="+", choices=("tcp", "pty"), default=["tcp", "pty"],
                   help="the links to measure (default both: tcp = socket://, pty)")
    p.add_argument("--samples", type=int, default=60_000, help="IMU samples (default 60000)")
    p.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    p.set_defaults(func=cmd_bench_ingest)

    p = what.add_parser(
        "codec", help="µs of Python per sample beyond the filter, and the wire encodings",
        description="Each service's own code on real payloads, without the bus: an "
        "estimator's decode → estimate → encode less the filter's run() on the same samples, "
        "the evaluator's decode → pair → score → error stream of six variants, the "
        "recorder's receive path and MCAP write of every stream; CPU µs per sample (best of "
        "--repeats) at batch sizes 1–128, against the targets (≤ 0.5 µs estimator, ≤ 1 µs "
        "evaluator and recorder: exit 1 when a batch of 128 misses one). Then one ImuBatch "
        "decoded and encoded as pydantic JSON, stdlib JSON and the CDR codec.")
    p.add_argument("--samples", type=int, default=4096, help="samples per run (default 4096)")
    p.add_argument("--repeats", type=int, default=5, help="runs; the best is shown (default 5)")
    p.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    p.set_defaults(func=cmd_bench_codec)
