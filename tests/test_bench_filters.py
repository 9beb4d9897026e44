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
