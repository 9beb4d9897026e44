"""`triax report`: PNG figures and a markdown RMS table, joined on input_seq = reference seq."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from triax.schemas import AttitudeEstimate, ReferenceAttitude, keys
from triax.services.evaluate.metrics import evaluate_quats
from triax.services.evaluate.report import make_report

from triax.conventions import euler_to_quat, ned_to_enu, quat_canonical, quat_to_euler
from triax.recording import LogWriter

RIG = "rep"
N = 600


def _ref(seq, q):
    e = quat_to_euler(q)
    return ReferenceAttitude(rig=RIG, seq=seq, t_device_ns=seq * 10_000_000, t_host_ns=seq,
                             quat_wxyz=tuple(float(v) for v in q),
                             euler_rad=tuple(float(v) for v in e))


def _est(variant, seq, input_seq, q):
    return AttitudeEstimate(rig=RIG, seq=seq, t_device_ns=input_seq * 10_000_000,
                            t_host_ns=seq, variant=variant,
                            quat_wxyz=tuple(float(v) for v in q),
                            euler_rad=tuple(float(v) for v in quat_to_euler(q)),
                            input_seq=input_seq, input_t_device_ns=input_seq * 10_000_000,
                            input_t_host_ns=seq)


@pytest.fixture
def recording(tmp_path):
    """Reference on seqs 100…599 only (the "movement"); 'offset' is 2° off in yaw, 'noisy'
    has random errors; estimates for seqs < 100 have no reference and must not count."""
    rng = np.random.default_rng(3)
    t = np.arange(N) * 0.01
    e_ref = np.stack([0.3 * np.sin(t), 0.2 * np.cos(0.5 * t), 1.0 * t], axis=-1)
    q_ref = quat_canonical(euler_to_quat(e_ref))
    q_off = euler_to_quat(e_ref + np.array([0.0, 0.0, np.radians(2.0)]))
    q_noisy = euler_to_quat(e_ref + rng.normal(0, np.radians(1.0), (N, 3)))
    q_noisy[:100] = euler_to_quat(e_ref[:100] + 1.0)  # huge errors where nothing is scored
    path = tmp_path / "r.mcap"
    with LogWriter(path) as w:
        for i in range(N):
            if i >= 100:
                w.write(keys.reference(RIG), _ref(i, q_ref[i]), i * 10_000_000)
            w.write(keys.attitude(RIG, "offset"), _est("offset", i, i, q_off[i]),
                    i * 10_000_000 + 1)
            w.write(keys.attitude(RIG, "noisy"), _est("noisy", i + 7, i, q_noisy[i]),
                    i * 10_000_000 + 2)
    arrays = {"ref": q_ref, "offset": q_off, "noisy": q_noisy}
    return path, arrays


def test_rms_table_and_pngs(recording, tmp_path):
    path, a = recording
    out = tmp_path / "out"
    results = make_report(path, out)
    assert set(results) == {f"{RIG}/offset", f"{RIG}/noisy"}
    scored = slice(100, N)
    for name in ("offset", "noisy"):
        want = evaluate_quats(ned_to_enu(a[name][scored]), ned_to_enu(a["ref"][scored]))
        got = results[f"{RIG}/{name}"]
        assert got["samples"] == N - 100
        for k, v in want.items():
            assert got[k] == pytest.approx(v, rel=1e-12, abs=1e-12), (name, k)
    off = results[f"{RIG}/offset"]
    assert off["yaw_rmse_deg"] == pytest.approx(2.0, abs=1e-9)
    assert off["roll_rmse_deg"] == pytest.approx(0.0, abs=1e-9)
    assert 0.7 < results[f"{RIG}/noisy"]["roll_rmse_deg"] < 1.3

    md = (out / "report.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith(f"| {RIG}/offset |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == str(N - 100)
    assert cells[2:] == [f"{off[k]:.2f}" for k in ("total_rmse_deg", "heading_rmse_deg",
                                                   "inclination_rmse_deg", "roll_rmse_deg",
                                                   "pitch_rmse_deg", "yaw_rmse_deg")]
    assert cells[-1] == "2.00"
    assert json.loads((out / "report.json").read_text())[f"{RIG}/noisy"]["samples"] == N - 100
    for name in ("offset", "noisy"):
        for kind in ("angles", "errors"):
            png = out / f"{RIG}_{name}_{kind}.png"
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            assert png.stat().st_size > 10_000
            assert f"]({png.name})" in md
    # as the thesis's figures: each angle of every variant over the reference, and the error
    # distribution of every variant
    for name in ("roll", "pitch", "yaw", "error_cdf"):
        png = out / f"{RIG}_{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
        assert f"]({png.name})" in md
    assert md.index(f"{RIG}_yaw.png") < md.index(f"{RIG}_offset_angles.png")


def test_a_recording_of_batches_reports_as_one_of_single_messages(recording, tmp_path):
    """The live bus records batches: the same samples in batch records give the same report."""
    from triax.schemas import codec

    from triax.recording import LogReader

    path, _ = recording
    by_key: dict[str, list] = {}
    for rec in LogReader(path):
        if rec.is_bus:
            by_key.setdefault(rec.topic, []).extend(rec.messages())
    batched = tmp_path / "b.mcap"
    with LogWriter(batched) as w:
        for key, msgs in by_key.items():
            for i in range(0, len(msgs), 16):
                part = msgs[i:i + 16]
                w.write(key, codec.from_messages(part), (i + 1) * 10_000_000)
    assert {r.schema_name for r in LogReader(batched) if r.is_bus} == {"triax.ReferenceBatch",
                                                           "triax.AttitudeBatch"}
    want = make_report(path, tmp_path / "singles")
    got = make_report(batched, tmp_path / "batches")
    assert got == want and got[f"{RIG}/offset"]["samples"] == N - 100


def test_the_runs_declination_is_applied_as_the_evaluator_did(recording, tmp_path):
    """The recording's EvaluationStats say the evaluator added −2° to 'offset''s heading (its
    estimates are 2° east of the reference): the report scores them the same way."""
    from triax.schemas import AngleRms, EvaluationStats

    path, _ = recording
    rms = AngleRms(roll_deg=0, pitch_deg=0, yaw_deg=0, total_deg=0, heading_deg=0,
                   inclination_deg=0)
    stats = EvaluationStats(rig=RIG, seq=0, t_device_ns=1, t_host_ns=1, variant="offset",
                            run=rms, n_run=1, declination_deg=-2.0)
    with_stats = tmp_path / "s.mcap"
    with LogWriter(with_stats) as w:
        from triax.recording import LogReader

        for rec in LogReader(path):
            if rec.is_bus:
                w.write(rec.topic, rec.decode(), rec.log_time_ns, rec.data)
        w.write(keys.evaluation(RIG, "offset"), stats, N * 10_000_000)
    res = make_report(with_stats, tmp_path / "a", plots=False)
    assert res[f"{RIG}/offset"]["yaw_rmse_deg"] == pytest.approx(0.0, abs=1e-9)
    assert "declination (-2°" in (tmp_path / "a" / "report.md").read_text()
    res = make_report(with_stats, tmp_path / "b", plots=False, declination_deg=0.0)
    assert res[f"{RIG}/offset"]["yaw_rmse_deg"] == pytest.approx(2.0, abs=1e-9)


def test_report_cli(recording, tmp_path):
    path, _ = recording
    out = tmp_path / "cli"
    r = subprocess.run([sys.executable, "-c",
                        "import sys; from triax.cli import main; sys.exit(main())",
                        "report", str(path), "-o", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(out / "report.md")
    assert "rep/offset: 500 samples" in r.stderr
