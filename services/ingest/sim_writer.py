"""Thin writer for the virtual rig: paces :func:`.sim.simulate` output onto a pty or TCP socket.

- pty: creates a pseudo-terminal (raw mode), makes ``LINK`` a symlink to its slave side and
  prints the path. Like ``socat PTY,waitslave`` it streams only while a reader has the port
  open (and pauses while none does), so a reader that opens the port gets the run from its
  start; sequence numbers make any loss across a reopen visible.
- tcp: listens on ``HOST:PORT`` and streams to one client at a time (pyserial URL
  ``socket://HOST:PORT``); a new client continues where the last one left off.

Pacing: real time (``speed=1``) writes every sample that is due in one write, then sleeps
until the next; ``speed=None`` writes as fast as the reader takes it.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import select
import socket
import sys
import termios
import time
import tty

from triax.services.ingest.sim import SimResult, encode_sample

SETTLE_S = 0.2  # after a reader appears, let it finish configuring (pyserial flushes on open)


class PtySink:
    def __init__(self, link: str) -> None:
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        os.close(slave)
        os.set_blocking(self.master, True)
        self.link = link
        if os.path.islink(link) or os.path.exists(link):
            os.unlink(link)
        os.symlink(self.path, link)
        self._poll = select.poll()
        self._poll.register(self.master, select.POLLHUP)

    def describe(self) -> str:
        return f"pty {self.path} (link {self.link})"

    def _reader_present(self, timeout_ms: int = 0) -> bool:
        return not any(ev & select.POLLHUP for _, ev in self._poll.poll(timeout_ms))

    def wait_reader(self, should_stop=lambda: False) -> bool:
        """Block until someone has the slave open; True when one appeared after waiting."""
        if self._reader_present():
            return False
        # POLLHUP is level-triggered: while nobody has the slave open, poll() returns at once
        # whatever its timeout, so waiting in poll() would spin a core
        while not self._reader_present():
            if should_stop():
                return False
            time.sleep(0.1)
        time.sleep(SETTLE_S)
        return True

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            if not self._reader_present():
                self.wait_reader()
            try:
                n = os.write(self.master, view)
            except OSError:  # EIO: no slave open right now
                time.sleep(0.01)
                continue
            view = view[n:]

    def drain(self, timeout_s: float = 10.0, linger_s: float = 0.5) -> None:
        """Wait until the reader has taken everything (bytes still queued on the slave)."""
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError:
            return
        try:
            # Bytes written to the master pass through the kernel's flip buffer before they
            # show in the slave's queue, so "empty" must hold for a while before we hang up.
            end = time.monotonic() + timeout_s
            buf = bytearray(4)
            empty_since = None
            while time.monotonic() < end and self._reader_present():
                fcntl.ioctl(fd, termios.FIONREAD, buf)
                now = time.monotonic()
                if int.from_bytes(buf, sys.byteorder) != 0:
                    empty_since = None
                elif empty_since is None:
                    empty_since = now
                elif now - empty_since >= linger_s:
                    break
                time.sleep(0.02)
        finally:
            os.close(fd)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            if os.path.islink(self.link) and os.readlink(self.link) == self.path:
                os.unlink(self.link)
        with contextlib.suppress(OSError):
            os.close(self.master)


class TcpSink:
    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.server = socket.create_server((host, port), reuse_port=False)
        self.host, self.port = self.server.getsockname()[:2]
        self.conn: socket.socket | None = None

    def describe(self) -> str:
        return f"tcp {self.host}:{self.port} (socket://{self.host}:{self.port})"

    def wait_reader(self, should_stop=lambda: False) -> bool:
        if self.conn is not None:
            return False
        self.server.settimeout(0.2)
        while True:
            try:
                conn, _ = self.server.accept()
                break
            except TimeoutError:
                if should_stop():
                    return False
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # pyserial's socket:// reader discards what is already waiting right after it connects
        # (reset_input_buffer on open), as its serial ports flush: the same settle as the pty's
        time.sleep(SETTLE_S)
        self.conn = conn
        return True

    def write(self, data: bytes) -> None:
        while True:
            self.wait_reader()
            try:
                self.conn.sendall(data)
                return
            except OSError:
                with contextlib.suppress(OSError):
                    self.conn.close()
                self.conn = None

    def drain(self, timeout_s: float = 10.0, linger_s: float = 1.0) -> None:
        """Wait until the kernel has sent everything, then give the reader ``linger_s`` to
        take it before we close (pyserial's socket reader drops a read that meets EOF)."""
        if self.conn is None:
            return
        end = time.monotonic() + timeout_s
        buf = bytearray(4)
        with contextlib.suppress(OSError):
            while time.monotonic() < end:
                fcntl.ioctl(self.conn.fileno(), termios.TIOCOUTQ, buf)
                if int.from_bytes(buf, sys.byteorder) == 0:
                    break
                time.sleep(0.02)
            self.conn.settimeout(linger_s)
            with contextlib.suppress(TimeoutError):
                while self.conn.recv(4096):
                    pass

    def close(self) -> None:
        for s in (self.conn, self.server):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()


def stream(result: SimResult, sink, speed: float | None = 1.0, chunk: int = 256,
           log=lambda msg: None) -> int:
    """Write every sample of ``result`` to ``sink``; returns the number written."""
    n = len(result)
    sink.wait_reader()
    t0 = time.monotonic()
    k = 0
    while k < n:
        if speed is None:
            j = min(n, k + chunk)
        else:
            if sink.wait_reader():  # paused while nobody listened: shift the timeline
                t0 = time.monotonic() - result.t_s[k] / speed
            now = time.monotonic() - t0
            due = result.t_s[k] / speed
            if now < due:
                time.sleep(due - now)
                now = time.monotonic() - t0
            # every sample whose time has come (at least one)
            j = k + 1
            while j < n and j - k < 4 * chunk and result.t_s[j] / speed <= now:
                j += 1
        sink.write(b"".join(encode_sample(result, i) for i in range(k, j)))
        k = j
    sink.drain()
    log(f"sim: wrote {n} samples in {time.monotonic() - t0:.2f} s")
    return n
