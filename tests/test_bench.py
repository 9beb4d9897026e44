"""The pipeline benchmarks run end to end and count what they claim (no timing asserted: speed
goals live in the benchmarks' tables, on a shared machine)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from triax.schemas import ImuSample, ReferenceAttitude, keys

from triax.bench import (
    PipelineRun,
    ReplayRun,
    bench_ingest,
    bench_replay,
    format_pipeline,
)
from triax.recording import LogWriter

CLI = [sys.executable, "-m", "triax.cli"]


@pytest.mark.slow
def test_bench_ingest_counts_every_sample_over_tcp():
    r = bench_ingest("tcp", samples=3000)
    # the simulator writes round(duration × rate) samples (the stream end, which the JSON
    # reader of before counted as one more, is no sample)
    assert r["received"] == 3000
    assert r["seconds"] > 0 and r["samples_per_s"] > 0


@pytest.mark.slow
def test_bench_pipeline_measures_every_stream_and_service(tmp_path):
    """A short run at 200 Hz with one estimator: every stream complete, the JSON contract,
    the services' CPU, RSS and the backlog their health reported."""
    out = tmp_path / "p.json"
    r = subprocess.run([*CLI, "bench", "pipeline", "--rate", "200", "--duration", "3",
                        "--variants", "madgwick", "--no-dashboard", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    d = json.loads(out.read_text())
    assert set(d) == {"rate_hz", "achieved_rate_hz", "duration_s", "streams", "services"}
    assert set(d["streams"]) == {"imu", "encoder", "reference", "attitude/madgwick", "recorder"}
    for name, s in d["streams"].items():
        assert s["lost"] == 0 and s["received"] == s["sent"] > 0, name
        assert 0 < s["p50_ms"] <= s["p99_ms"] <= s["max_ms"], name
    assert d["streams"]["imu"]["sent"] == 600  # 3 s at 200 Hz
    assert d["streams"]["recorder"]["sent"] == 4 * 600
    est = d["services"]["estimate-madgwick"]
    assert est["cpu_pct"] > 0 and est["rss_peak_mb"] > 50 and "queued_peak" in est
    assert "foxglove" in d["services"] and "dashboard" not in d["services"]
    assert "queued max" in r.stdout and "attitude/madgwick" in r.stdout


def test_proc_counters_see_a_new_file_and_a_new_thread(tmp_path):
    import os
    import threading

    from triax.bench.common import ProcStats, fd_count, thread_count

    me = os.getpid()
    fds, threads = fd_count(me), thread_count(me)
    stop = threading.Event()
    th = threading.Thread(target=stop.wait)
    with open(tmp_path / "f", "w"):
        th.start()
        try:
            assert fd_count(me) == fds + 1 and thread_count(me) == threads + 1
            p = ProcStats(me)
            p.sample(1.0)
            assert p.fds == [(1.0, fds + 1)] and p.threads == [(1.0, threads + 1)]
        finally:
            stop.set()
            th.join()
    assert fd_count(2**22 + 12345) is None and thread_count(2**22 + 12345) is None


def test_soak_table_takes_each_value_at_its_time():
    from triax.bench.soak import format_soak, soak_rows

    ts = [float(t) for t in range(0, 661, 5)]  # a minute of warm-up, then 10 minutes
    rss = [(t, 3.0 if t < 60 else 100.0 + (t - 60) / 60) for t in ts]  # +1 MB a minute
    fds = [(t, 20 if t < 360 else 25) for t in ts]
    threads = [(t, 5) for t in ts]
    minutes, rows = soak_rows({"recorder": (rss, fds, threads), "gone": ([], [], [])}, 3)
    assert minutes == pytest.approx([1.0, 6.0, 11.0])
    assert rows == {"recorder": [(100.0, 20, 5), (105.0, 25, 5), (110.0, 25, 5)]}
    text = format_soak(minutes, rows)
    line = next(ln for ln in text.splitlines() if ln.startswith("recorder"))
    assert "100 / 20 / 5" in line and "110 / 25 / 5" in line and line.endswith("+10.0%")


@pytest.mark.slow
def test_bench_soak_samples_every_service(tmp_path):
    out = tmp_path / "s.json"
    r = subprocess.run([*CLI, "bench", "soak", "--minutes", "0.1", "--rate", "200", "--every",
                        "0.5", "--columns", "3", "--variants", "madgwick", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    d = json.loads(out.read_text())
    assert d["streams"]["attitude/madgwick"]["lost"] == 0
    soak = d["soak"]
    assert len(soak["minutes"]) == 3 and soak["minutes"][0] < soak["minutes"][1]
    assert {"ingest", "estimate-madgwick", "recorder", "evaluator"} <= set(soak["rows"])
    for name, cells in soak["rows"].items():
        assert all(rss > 10 and fds > 2 and threads >= 1 for rss, fds, threads in cells), name
    assert "RSS MB / open fds / threads" in r.stdout


def _recording(path, n: int = 1500) -> None:
    """n IMU samples at 100 Hz and a reference for each."""
    with LogWriter(path) as w:
        for i in range(n):
            common = dict(rig="src", seq=i, t_device_ns=i * 10_000_000, t_host_ns=1 + i)
            w.write(keys.imu("src"), ImuSample(**common, gyr_rad_s=(0.01, 0.0, 0.0),
                                               acc_m_s2=(0.0, 0.0, -9.81),
                                               mag_gauss=(0.2, 0.0, 0.4)), 1 + i)
            w.write(keys.reference("src"), ReferenceAttitude(
                **common, quat_wxyz=(1.0, 0.0, 0.0, 0.0), euler_rad=(0.0, 0.0, 0.0)), 1 + i)


@pytest.mark.slow
def test_bench_replay_has_every_sample_estimated_and_recorded(tmp_path):
    path = tmp_path / "r.mcap"
    _recording(path)
    r = bench_replay(ReplayRun(path, 100.0, ["madgwick", "ekf_dcm"]))
    assert r["samples"] == 1500 and r["recorded"] == 1500 and r["complete"]
    assert r["variants"] == {"madgwick": {"estimates": 1500}, "ekf_dcm": {"estimates": 1500}}
    assert r["seconds"] > 0


def test_format_pipeline_shows_the_backlog_columns():
    run = PipelineRun(100.0, 1.0)
    assert run.batch_ms == 5.0  # as triax up
    result = {"rate_hz": 100.0, "achieved_rate_hz": 99.5, "duration_s": 1.0,
              "streams": {"imu": {"sent": 10, "received": 10, "lost": 0, "p50_ms": 1.0,
                                  "p99_ms": 2.0, "max_ms": 3.0}},
              "services": {"evaluator": {"cpu_pct": 5.0, "rss_peak_mb": 100.0,
                                         "queued_peak": 17, "lag_ms_max": 4},
                           "sim": {"cpu_pct": 1.0, "rss_peak_mb": 90.0}}}
    text = format_pipeline(result)
    row = next(line for line in text.splitlines() if line.startswith("evaluator"))
    assert row.split()[-2:] == ["17", "4"]
    assert next(line for line in text.splitlines() if line.startswith("sim")).split()[-1] == \
        "90.0"
    assert "99.5 %" in text
