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
