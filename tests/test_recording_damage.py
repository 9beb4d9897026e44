"""Damaged and foreign files: every chunk's CRC is checked, a damaged chunk or record is listed
and skipped (never silently), the reading goes on after it, and a file that is not MCAP is a
one-line error — in the reader and in `triax inspect`, `report` and `replay`."""

from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path

import pytest
from support import free_port
from triax.schemas import AttitudeEstimate, ImuSample, ReferenceAttitude, keys

from triax.recording import LogReader, LogWriter, NotMcapError, read_log, unreadable

RIG = "dmg"
N = 600

#: nothing listens in these tests (triax replay says so and would exit 1)
REPLAY = ("replay", "--allow-no-consumer")


def _write(path: Path, n: int = N, chunk_size: int = 4096) -> Path:
    with LogWriter(path, chunk_size=chunk_size) as w:
        for i in range(n):
            c = dict(rig=RIG, seq=i, t_device_ns=i * 10_000_000, t_host_ns=10**18 + i * 10**7)
            w.write(keys.imu(RIG), ImuSample(**c, gyr_rad_s=(i * 1e-3, 0.0, 0.0),
                                             acc_m_s2=(0.0, 0.0, -9.81),
                                             mag_gauss=(0.2, 0.0, 0.4)), c["t_host_ns"])
            w.write(keys.reference(RIG), ReferenceAttitude(
                **c, quat_wxyz=(1.0, 0.0, 0.0, 0.0), euler_rad=(0.0, 0.0, 0.0)), c["t_host_ns"])
            w.write(keys.attitude(RIG, "madgwick"), AttitudeEstimate(
                **c, variant="madgwick", quat_wxyz=(1.0, 0.0, 0.0, 0.0),
                euler_rad=(0.0, 0.0, 0.0), input_seq=i, input_t_device_ns=c["t_device_ns"],
                input_t_host_ns=c["t_host_ns"]), c["t_host_ns"])
    return path


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    return _write(tmp_path_factory.mktemp("dmg") / "good.mcap")


def _records(path):
    return [(r.topic, r.log_time_ns, r.data) for r in LogReader(path)]


def _chunk_offsets(data: bytes) -> list[int]:
    """Start of every chunk record (opcode 0x06) in the data section, by walking the records."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        op, length = data[pos], int.from_bytes(data[pos + 1:pos + 9], "little")
        if op == 0x0F:  # DataEnd
            break
        if op == 0x06:
            out.append(pos)
        pos += 9 + length
    return out


def _changed(data: bytes, offset: int, mask: int = 0x01) -> bytes:
    b = bytearray(data)
    b[offset] ^= mask
    return bytes(b)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c",
                           "import sys; from triax.cli import main; sys.exit(main())", *args],
                          capture_output=True, text=True, timeout=120)


def test_a_flipped_bit_in_a_chunk_skips_that_chunk_only(good, tmp_path):
    data = good.read_bytes()
    starts = _chunk_offsets(data)
    assert len(starts) > 20
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(_changed(data, starts[10] + 200))  # inside chunk 11's compressed data
    orig = _records(good)
    reader = LogReader(bad)
    got = [(r.topic, r.log_time_ns, r.data) for r in reader]
    assert [d.what for d in reader.defects] == ["chunk 11"]
    lost = reader.defects[0].messages
    assert lost and reader.messages_lost == lost == len(orig) - len(got)
    assert reader.chunks == len(starts) - 1
    kept = iter(orig)  # what was read is the original, in order, minus one chunk's messages
    assert all(any(r == o for o in kept) for r in got)

    r = _cli("inspect", str(bad))
    assert r.returncode == 1
    assert "DAMAGED chunk 11" in r.stdout and f"{lost} messages skipped" in r.stdout
    r = _cli("inspect", str(bad), "--json")
    assert r.returncode == 1 and "chunk 11" in r.stderr
    out = json.loads(r.stdout)
    assert out["defects"][0]["what"] == "chunk 11" and out["messages_lost"] == lost
    r = _cli("report", str(bad), "-o", str(tmp_path / "rep"))
    assert r.returncode == 0, r.stderr
    assert "warning" in r.stderr and "chunk 11" in r.stderr and "Traceback" not in r.stderr
    assert "damaged" in (tmp_path / "rep" / "report.md").read_text()
    r = _cli(*REPLAY, str(bad), "--speed", "max", "--wait", "0", "--linger", "0",
             "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 0, r.stderr
    assert "warning" in r.stderr and "chunk 11" in r.stderr
    replayed = sum(int(line.split(":")[-1]) for line in r.stderr.splitlines()
                   if line.startswith("  triax/"))
    assert replayed == sum(t in (keys.imu(RIG), keys.reference(RIG)) for t, _, _ in got)


@pytest.mark.parametrize("finished", [True, False], ids=["with-summary", "cut-short"])
def test_a_damaged_record_length_does_not_end_the_reading(good, tmp_path, finished):
    """The length field of a chunk record broken: reading resumes at the next chunk (from the
    summary's chunk index, or by finding a chunk that checks out when there is no summary)."""
    data = good.read_bytes()
    starts = _chunk_offsets(data)
    b = bytearray(data)
    b[starts[5] + 6] ^= 0x40  # a huge length
    if not finished:
        b = b[:starts[-2]]  # a killed recorder's file: no summary, no footer
    bad = tmp_path / "len.mcap"
    bad.write_bytes(bytes(b))
    reader = LogReader(bad)
    got = list(reader)
    assert len(reader.defects) == 1 and reader.defects[0].what == "record"
    assert "past the end of the file" in reader.defects[0].detail
    assert reader.chunks == (len(starts) - 1 if finished else len(starts) - 3)
    assert reader.truncated is not finished
    assert len(got) > 0.85 * 3 * N * (1 if finished else 0.9)


def test_a_damaged_chunk_opcode_or_summary_is_reported(good, tmp_path):
    data = good.read_bytes()
    starts = _chunk_offsets(data)
    op = tmp_path / "op.mcap"
    op.write_bytes(_changed(data, starts[3], 0x80))
    reader = LogReader(op)
    n = len(list(reader))
    assert reader.defects and reader.defects[0].what == "record"
    assert reader.messages_lost == len(_records(good)) - n > 0

    summary_start = int.from_bytes(data[-28:-20], "little")  # the footer's first field
    assert summary_start
    sm = tmp_path / "summary.mcap"
    sm.write_bytes(_changed(data, summary_start + 40))
    reader = LogReader(sm)
    assert len(list(reader)) == len(_records(good))
    assert [d.what for d in reader.defects] == ["summary"]


def test_no_flipped_bit_changes_what_is_read_silently(tmp_path):
    """Flip one bit at 400 places across a small file: reading never raises, what it yields is
    always original messages in order, and whenever it is not all of them — or anything else
    in the file changed — a defect says so."""
    path = _write(tmp_path / "small.mcap", n=120, chunk_size=2048)
    data = path.read_bytes()
    orig = _records(path)
    rng = random.Random(4)
    silent = 0
    for k in range(400):
        bit = rng.randrange(8, len(data) * 8)  # not the magic (that is NotMcapError's)
        f = tmp_path / "f.mcap"
        f.write_bytes(_changed(data, bit // 8, 1 << bit % 8))
        reader = LogReader(f)
        got = [(r.topic, r.log_time_ns, r.data) for r in reader]
        kept = iter(orig)
        assert all(any(r == o for o in kept) for r in got), k
        if got != orig:
            assert reader.defects, (k, bit // 8)
        silent += not reader.defects
    assert silent == 0  # the data section, summary and footer CRCs cover every other byte


@pytest.mark.parametrize("content", [b"", b"root:x:0:0:root:/root:/bin/bash\n" * 20,
                                     random.Random(1).randbytes(5000), b"\x89MCAP"],
                         ids=["empty", "text", "random", "short"])
def test_a_file_that_is_not_mcap_is_a_one_line_error(tmp_path, content):
    f = tmp_path / "x.mcap"
    f.write_bytes(content)
    with pytest.raises(NotMcapError, match="not an MCAP file"):
        list(LogReader(f))
    assert unreadable(f)[0] == 1
    for args in (("inspect", str(f)), ("inspect", str(f), "--json"),
                 ("report", str(f), "-o", str(tmp_path / "r")),
                 ("replay", str(f), "--wait", "0", "--linger", "0")):
        r = _cli(*args)
        assert r.returncode == 1, (args, r.stderr)
        line = r.stderr.strip()
        assert "\n" not in line and line.startswith(f"triax {args[0]}: {f}: not an MCAP file (")
        if content in (b"", b"root:x:0:0:root:/root:/bin/bash\n" * 20):
            assert line.endswith("(empty file)" if not content else "(a text file)")
        assert r.stdout == ""


def test_several_files_at_once(good, tmp_path):
    second = _write(tmp_path / "second.mcap", n=50)
    r = _cli("inspect", str(good), str(second), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert [o["file"] for o in out] == [str(good), str(second)]
    assert [o["topics"][keys.imu(RIG)]["count"] for o in out] == [N, 50]
    r = _cli("inspect", str(good), str(second))
    assert r.returncode == 0 and r.stdout.count("triax.ImuSample") == 2
    r = _cli("report", str(good), str(second), "-o", str(tmp_path / "rep"))
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == [str(tmp_path / "rep" / "good" / "report.md"),
                                str(tmp_path / "rep" / "second" / "report.md")]
    r = _cli(*REPLAY, str(good), str(second), "--speed", "max", "--wait", "0", "--linger",
             "0", "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 0, r.stderr
    assert f"triax replay: {2 * N} messages" in r.stderr
    assert "triax replay: 100 messages" in r.stderr
    # one missing among good ones: the others are still done, the exit code says so
    r = _cli("inspect", str(good), str(tmp_path / "nope.mcap"))
    assert r.returncode == 2 and "no such file" in r.stderr and "triax.ImuSample" in r.stdout


def test_read_log_keeps_its_contract(good):
    records, reader = read_log(good)
    assert sum(r.is_bus for r in records) == 3 * N
    assert reader.finalized and not reader.truncated and not reader.defects
    assert reader.messages_lost == 0


def test_messages_that_fail_their_schema_are_skipped_and_counted(tmp_path):
    """A CRC-clean file from another writer with messages that are not what their schema says:
    report and replay leave them out with a warning instead of a traceback."""
    path = _write(tmp_path / "ok.mcap", n=20)
    bad = tmp_path / "foreign.mcap"
    with LogWriter(bad) as w:
        for r in LogReader(path):
            for msg in r.messages() if r.is_bus else ():
                w.write(r.topic, msg, r.log_time_ns,
                        data=b'{"seq": "x"}' if msg.seq in (3, 7) else None)
    r = _cli("report", str(bad), "-o", str(tmp_path / "rep"))
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert "18 samples" in r.stderr  # 20 estimates and references, 2 of each left out
    assert "4 messages failed their schema" in (tmp_path / "rep" / "report.md").read_text()
    r = _cli(*REPLAY, str(bad), "--speed", "max", "--wait", "0", "--linger", "0",
             "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert f"2 messages on {keys.imu(RIG)} fail their schema" in r.stderr
    assert "triax replay: 36 messages" in r.stderr
