"""`triax bench filters` shows VQF's per-call Python cost beside ours, and `triax bench startup`
times what it says (no timing asserted: speed goals live in the tables)."""

from __future__ import annotations

import pytest
from triax.services.estimate.bench import bench_filters, format_table

from triax.bench_startup import format_table as startup_table
from triax.bench_startup import time_command


def test_bench_filters_has_vqfs_update_and_the_ratio_to_it():
    pytest.importorskip("vqf")
    result = bench_filters(["madgwick"], n=2000, repeats=2, update_calls=200, big_n=0)
    row = result["filters"]["madgwick"]
    vqf = result["peers"]["vqf"]
    assert vqf["update_us"] > 0 and vqf["batch_us_per_sample"] > 0
    assert row["update_ratio_vqf_min"] <= row["update_ratio_vqf"] <= row["update_ratio_vqf_max"]
    table = format_table(result)
    header, vqf_row = table.splitlines()[1], table.splitlines()[-2]
    assert header.count("÷ vqf") == 2
    assert vqf_row.split()[0] == "vqf" and f"{vqf['update_us']:.2f}" in vqf_row
    assert "load" in table.splitlines()[0]


def test_startup_times_a_command_and_its_exit_code():
    usage = time_command(["frobnicate"], 1)
    assert usage["exit"] == 2 and usage["median_s"] > 0
    table = startup_table({"load_before": 1.0, "commands": [usage], "up": [{
        "cold": True, "variants": ["a", "b"], "first_estimate_s": {"a": 1.0, "b": 2.5},
        "all_estimating_s": 2.5, "missing": [], "services_running_s": 1.5,
        "progress_lines": 10, "exit": 0}]})
    assert "triax frobnicate" in table
    assert "cold: every estimator estimating" in table and "last: b" in table


def test_bench_filters_runs_a_variant_on_the_parameters_given(tmp_path, capsys):
    """``--params``: the variant is built from them (a bad value fails where make_filter
    checks it), the table and the JSON say which fields were not the defaults; a file that is
    not a parameter file is a clear error, exit 2."""
    import json
    from pathlib import Path

    from triax.cli import main

    with pytest.raises(ValueError, match="budget_gyro_scale"):
        bench_filters(["ekf_dcm_ext"], n=2000, repeats=1, update_calls=10, big_n=0,
                      with_vqf=False, params={"ekf_dcm_ext": {"budget_gyro_scale": -1.0}})
    off = Path(__file__).resolve().parents[1] / "docs" / "bench" / "budget_off.toml"
    out = tmp_path / "b.json"
    assert main(["bench", "filters", "--filters", "ekf_dcm_ext,madgwick", "--samples", "2000",
                 "--repeats", "1", "--big", "0", "--params", str(off), "--json",
                 str(out)]) == 0
    assert "ekf_dcm_ext: not its defaults: budget_gyro_bias_rad_s = 0.0" in capsys.readouterr().out
    assert json.loads(out.read_text())["params"] == {
        "ekf_dcm_ext": {**dict.fromkeys(("budget_gyro_bias_rad_s", "budget_gyro_scale",
                                         "budget_acc_bias_g", "budget_mag_err",
                                         "budget_mag_delay_s"), 0.0),
                        "budget_ang_acc_psd": -1.0}}
    bad = tmp_path / "bad.toml"
    bad.write_text("[ekf_dcm_ext]\nno_such_field = 1\n")
    assert main(["bench", "filters", "--filters", "ekf_dcm_ext", "--params", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("triax bench: ") and "no_such_field" in err
