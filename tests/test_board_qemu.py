"""The emulated board: the reference firmware (``SENSOR=emulated``) on QEMU's netduinoplus2
(an STM32F405) as the rig of ``triax up --board qemu``. Its USART1 stream goes through
``triax board``'s TCP port to ingest; the run records every variant and the board's own
estimate, scored against the encoders of the on-board turntable profile.

Needs Debian's ``qemu-system-arm`` and ``gcc-arm-none-eabi`` (``.ci/run`` installs them).
"""

from __future__ import annotations

import argparse
import glob
import shutil
import subprocess
import sys

import numpy as np
import pytest
from support import up_port_args

from triax.board import as_board_service, build_image, qemu_argv
from triax.compose import Service
from triax.recording import read_log

RATE_HZ = 100.0
RUN_S = 30


def test_the_simulator_service_becomes_the_board():
    sim = Service("sim", ["triax", "sim", "--scenario", "TN2-X", "--rate", "100", "--duration",
                          "150", "--tcp", "5760", "--host", "127.0.0.1", "--speed", "max"])
    board = as_board_service(sim)
    assert board.name == "sim"
    assert board.command == ["triax", "board", "--scenario", "TN2-X", "--rate", "100",
                             "--duration", "150", "--tcp", "5760", "--host", "127.0.0.1"]


def test_boot_configuration_names_the_scenario_and_rate():
    argv = qemu_argv("stdio", "TN2-M", 819.2, 7, 60.0)
    loaders = [a for a in argv if a.startswith("loader,")]
    assert loaders == ["loader,addr=0x2001ff00,data=0x54524958,data-len=4",
                       "loader,addr=0x2001ff04,data=0x9,data-len=4",  # TN2-M is the 10th
                       "loader,addr=0x2001ff08,data=0x7,data-len=4",
                       "loader,addr=0x2001ff0c,data=0xc8000,data-len=4",  # 819 200 mHz
                       "loader,addr=0x2001ff10,data=0x3c,data-len=4"]


def test_up_dry_run_shows_the_board_in_place_of_the_simulator():
    r = subprocess.run([sys.executable, "-m", "triax.cli", "up", "--board", "qemu", "--dry-run",
                        *up_port_args()], capture_output=True, text=True, check=True)
    sim = [ln for ln in r.stdout.splitlines() if ln.startswith("sim:")]
    assert sim and sim[0].startswith("sim: triax board --scenario TN2-XYZ --rate 100")


def _last(records, topic_end):
    msgs = [m for r in records if r.topic.endswith(topic_end) for m in r.messages()]
    assert msgs, f"nothing on …{topic_end}"
    return msgs


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("qemu-system-arm") is None, reason="no qemu-system-arm")
def test_up_board_qemu_records_and_scores_every_variant_and_the_board(tmp_path):
    assert build_image() is None
    out = tmp_path / "rec"
    rig = "qemu1"
    proc = subprocess.run(
        [sys.executable, "-m", "triax.cli", "up", "--board", "qemu", "--for", f"{RUN_S}s",
         "--rig", rig, "--out", str(out), *up_port_args()],
        capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    files = glob.glob(str(out / "*.mcap"))
    assert len(files) == 1
    records, _ = read_log(files[0])
    imu = _last(records, f"{rig}/imu")
    t_dev = np.array([m.t_device_ns for m in imu]) * 1e-9
    t_host = np.array([m.t_host_ns for m in imu]) * 1e-9
    # the frames the board's own clock says it sent (an overrun — QEMU starved by the host —
    # shows as a longer step) against those that arrived
    expected = round((t_dev[-1] - t_dev[0]) * RATE_HZ) + 1
    wall_rate = (len(imu) - 1) / (t_host[-1] - t_host[0])
    print(f"\nemulated board: {len(imu)} samples of {expected} expected over "
          f"{t_dev[-1] - t_dev[0]:.2f} s device time, {t_host[-1] - t_host[0]:.2f} s wall "
          f"({wall_rate:.2f} Hz as ingest saw them)")
    assert len(imu) >= 0.99 * expected
    # the stream covers the run less ingest's own start (seconds on a loaded host)
    assert len(imu) >= 0.99 * RATE_HZ * (RUN_S - 10)
    # QEMU runs its clock in host time: a host too loaded to run it loses SysTick ticks, and
    # the board then samples below its rate (measured: 91 Hz at load 11 on 2 cores)
    assert wall_rate >= 0.8 * RATE_HZ
    health = _last(records, f"{rig}/health/ingest")[-1].counters
    for name in ("crc_errors", "bad_header", "lost_frames", "seq_resets", "board_lost",
                 "board_invalid", "board_unpaired"):
        assert health[name] == 0, (name, health)
    assert health["board_samples"] == health["imu_samples"]
    imu_seqs = [m.seq for m in imu]
    from triax.services.estimate import VARIANTS

    for variant in [*VARIANTS, "board"]:
        est = _last(records, f"{rig}/attitude/{variant}")
        assert [m.input_seq for m in est] == imu_seqs, variant  # every sample, in order
        stats = _last(records, f"{rig}/eval/{variant}")[-1]
        assert stats.n_run >= 0.95 * len(imu), variant
        assert stats.run.inclination_deg < 5.0, (variant, stats.run)
    board = _last(records, f"{rig}/eval/board")[-1].run
    twin = _last(records, f"{rig}/eval/ekf_dcm_ext")[-1].run
    # the board runs ekf_dcm_ext in float32 on the same samples (the magnetometer raw: ingest's
    # calibration reaches the PC filters only once it has fitted one)
    print(f"board vs ekf_dcm_ext, RMS total: {board.total_deg:.3f}° / {twin.total_deg:.3f}°")


def test_board_rejects_bad_settings(tmp_path):
    from triax.board import check_board

    args = argparse.Namespace(pty=None, tcp=None, rate=100.0, duration=1.0, host="127.0.0.1")
    assert "required" in check_board(args)
    args.tcp, args.rate = 1, 5000.0
    assert "--rate" in check_board(args)
