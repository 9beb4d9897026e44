"""The recorder when the disk fails it (issue 10 item 6), for real: a full file system (a small
tmpfs, mounted in a private mount namespace with `unshare`), a read-only one, and a stop while
data pours in."""

from __future__ import annotations

import contextlib
import functools
import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
from support import free_port, triax_cmd, wait_for, wire
from test_recorder import bus_messages, messages
from triax.schemas import ServiceHealth, keys

from triax.bus import BusSettings, open_bus
from triax.recording import read_log

RIG = "rf1"
_MOUNT_THEN_RUN = 'mount -t tmpfs -o "$1" tmpfs "$2" || exit 99; shift 2; "$@"; rc=$?; ' \
    'cp "$OUT"/*.mcap "$KEEP"/ 2>/dev/null; exit $rc'


def _unshare() -> list[str]:
    base = ["unshare", "--mount", "--propagation", "private"]
    return base if os.geteuid() == 0 else [*base[:2], "--map-root-user", *base[2:]]


@functools.cache
def _tmpfs_error() -> str | None:
    """Why a private tmpfs cannot be mounted here, or None."""
    if shutil.which("unshare") is None:
        return "no unshare(1)"
    probe = Path(f"/tmp/triax-tmpfs-probe-{os.getpid()}")
    probe.mkdir(exist_ok=True)
    try:
        res = subprocess.run([*_unshare(), "sh", "-c", 'mount -t tmpfs -o size=64k tmpfs "$0"',
                              str(probe)], capture_output=True, text=True, timeout=30)
    finally:
        probe.rmdir()
    return None if res.returncode == 0 else f"cannot mount a tmpfs: {res.stderr.strip()}"


def on_tmpfs(out: Path, keep: Path, options: str, cmd: list[str], **kw) -> subprocess.Popen:
    """``cmd`` with a fresh tmpfs (mount ``options``) on ``out``, visible to it alone; the
    MCAP files it leaves there are copied to ``keep`` when it exits."""
    if _tmpfs_error():
        pytest.skip(_tmpfs_error())
    out.mkdir(exist_ok=True)
    keep.mkdir(exist_ok=True)
    env = dict(os.environ, OUT=str(out), KEEP=str(keep))
    return subprocess.Popen([*_unshare(), "sh", "-c", _MOUNT_THEN_RUN, "tmpfs-run", options,
                             str(out), *cmd], env=env, start_new_session=True, **kw)


def kill_group(proc: subprocess.Popen) -> None:
    """The shell and the recorder it runs."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(10)


class Feed:
    """A bus the recorder connects to, its health, and a publisher thread."""

    def __init__(self) -> None:
        self.ep = f"tcp/127.0.0.1:{free_port()}"
        self.bus = open_bus(BusSettings(listen=(self.ep,)))
        self.health: list[ServiceHealth] = []
        self.sub = self.bus.subscribe(ServiceHealth, keys.health(RIG, "recorder"),
                                      self.health.append)
        self.sent: list[tuple[str, object]] = []
        self.stop = threading.Event()
        self._thread: threading.Thread | None = None

    def record_args(self, out: Path, *extra: str) -> list[str]:
        return triax_cmd("record", "--out", str(out), "--rig", RIG, "--connect", self.ep,
                         "--log-level", "warning", *extra)

    def pour(self, n: int, pause_s: float = 0.0) -> None:
        """Publish n rounds of every stream on a thread, until stopped."""
        items = messages(n, RIG)
        pubs: dict = {}

        def run():
            for key, msg in items:
                if self.stop.is_set():
                    return
                if key not in pubs:
                    pubs[key] = self.bus.publisher(type(msg), key)
                self.sent.append((key, pubs[key].put(msg) or msg))  # as sent (stamped)
                if pause_s:
                    time.sleep(pause_s)

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self.stop.set()
        if self._thread is not None:
            self._thread.join(10)
        self.sub.close()
        self.bus.close()


def test_full_disk_ends_the_recording_cleanly_with_error_health_and_a_summary(tmp_path):
    feed = Feed()
    out, keep = tmp_path / "disk", tmp_path / "kept"
    proc = on_tmpfs(out, keep, "size=256k", feed.record_args(out, "--compression", "none",
                                                             "--chunk-size", "16k"),
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for(lambda: feed.health or proc.poll() is not None, 30), "no health"
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.3)
        feed.pour(4000, pause_s=0.0002)  # ≈ 8 MB of JSON for a 256 kB disk
        stdout, stderr = proc.communicate(timeout=60)  # it stops by itself
        assert wait_for(lambda: feed.health[-1].state == "error", 5)
    finally:
        if proc.poll() is None:
            kill_group(proc)
        feed.close()
    assert proc.returncode == 1, stderr
    assert "Traceback" not in stderr, stderr
    summary = [ln for ln in stderr.splitlines()
               if ln.startswith("triax record:") and "messages in" in ln]
    assert len(summary) == 1 and "write failed: No space left on device" in summary[0], stderr
    last = feed.health[-1]
    assert last.counters["write_errors"] >= 1 and last.counters["errors"] >= 1
    assert "No space left on device" in last.last_error
    (path,) = keep.glob("*.mcap")
    assert stdout.split() == [str(out / path.name)]
    records, reader = read_log(path)
    kept = int(summary[0].split("chunk: ")[1].split()[0])  # "… chunk: N messages in …"
    got = bus_messages(records)
    assert sum(len(v) for v in got.values()) == kept > 100
    for key, data in got.items():  # every message kept is one that was sent, in order, whole
        if "/health/" in key:
            continue  # the recorder's own
        want = [wire(m) for k, m in feed.sent if k == key]
        assert data == want[:len(data)], key
    assert reader.finalized and not reader.truncated, reader.error  # ended with a footer
    from mcap.reader import make_reader

    with open(path, "rb") as f:  # the mcap package reads it to the end as well
        assert sum(1 for _ in make_reader(f).iter_messages()) == len(records)


def test_read_only_out_is_refused_at_start(tmp_path):
    feed = Feed()
    out = tmp_path / "ro"
    proc = on_tmpfs(out, tmp_path / "kept", "ro,size=64k", feed.record_args(out),
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        stdout, stderr = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        kill_group(proc)
        stdout, stderr = proc.communicate()
        pytest.fail(f"the recorder ran on with a read-only --out: {stderr[-500:]}")
    finally:
        feed.close()
    assert proc.returncode == 2, stderr
    assert stderr.strip().splitlines() == [
        f"triax record: cannot write to {out}: Read-only file system (--out)"]


def test_stopping_while_data_pours_in_is_clean(tmp_path):
    feed = Feed()
    proc = subprocess.Popen(feed.record_args(tmp_path), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for(lambda: feed.health, 30), "no health"
        time.sleep(0.3)
        feed.pour(20000)
        assert wait_for(lambda: len(feed.sent) > 2000, 30)
        proc.send_signal(signal.SIGINT)  # while messages keep arriving
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        feed.close()
    assert proc.returncode == 0, stderr
    assert "write errors 0" in stderr and "Traceback" not in stderr, stderr
    (path,) = tmp_path.glob("*.mcap")
    records, reader = read_log(path)
    assert reader.finalized
    got = bus_messages(records)
    for key, data in got.items():
        if "/health/" not in key:  # the recorder's own are recorded too
            want = [wire(m) for k, m in feed.sent if k == key]
            assert data == want[:len(data)], key
    assert feed.health[-1].state == "stopped"
    assert feed.health[-1].counters["written"] == sum(len(v) for v in got.values())
