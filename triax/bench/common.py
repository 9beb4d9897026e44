"""What every bench shares: free ports, a process's CPU and memory from ``/proc``, the
verdict constants, and the verbs' argument types."""

from __future__ import annotations

import argparse
import os
import socket
from dataclasses import dataclass, field

MAX_P99_MS = 5.0
MIN_ACHIEVED = 0.99
_CLK = os.sysconf("SC_CLK_TCK")
_PAGE = os.sysconf("SC_PAGE_SIZE")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---- /proc ---------------------------------------------------------------------------------
def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process, s (None once it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / _CLK


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * _PAGE / 2**20
    except OSError:
        return None


def fd_count(pid: int) -> int | None:
    """Open file descriptors of a process (None once it is gone)."""
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None


def thread_count(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("Threads:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


@dataclass
class ProcStats:
    """CPU over a window; RSS, open files and threads sampled over time, of one process."""

    pid: int
    cpu0: float | None = None
    cpu1: float | None = None
    rss: list[tuple[float, float]] = field(default_factory=list)  #: (monotonic, MB)
    fds: list[tuple[float, int]] = field(default_factory=list)  #: (monotonic, count)
    threads: list[tuple[float, int]] = field(default_factory=list)

    def sample(self, now: float) -> None:
        """RSS, fds and threads now, and the CPU time so far (the last value stays when the
        process ends)."""
        v = rss_mb(self.pid)
        if v is not None:
            self.rss.append((now, v))
        for series, n in ((self.fds, fd_count(self.pid)), (self.threads,
                                                            thread_count(self.pid))):
            if n is not None:
                series.append((now, n))
        cpu = cpu_seconds(self.pid)
        if cpu is not None and self.cpu0 is not None:
            self.cpu1 = cpu


def variants_arg(text: str) -> list[str] | None:
    if text == "all":
        return None
    names = [v for v in text.split(",") if v]
    if not names:
        raise argparse.ArgumentTypeError("give 'all' or a comma list of variants")
    return names


def rate_arg(text: str) -> float | None:
    if text == "max":
        return None
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError("rate must be positive or 'max'")
    return v


def interrupt_on_stop_signals() -> None:
    """SIGINT and SIGTERM raise KeyboardInterrupt, so that the services a bench started are
    stopped (the supervisor's ``finally``) instead of orphaned."""
    from triax.runner import on_stop_signals

    def interrupt() -> None:
        raise KeyboardInterrupt

    on_stop_signals(interrupt)
