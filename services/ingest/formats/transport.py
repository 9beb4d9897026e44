"""Ports besides pyserial's: ``udpin:HOST:PORT`` (listen; replies go to the last sender),
``udpout:HOST:PORT`` (send there, take what comes back), ``udp:`` (= udpin) and ``tcp:HOST:PORT``
(pyserial's ``socket://``) — the spellings MAVLink tools use. Any format can be read over them
(a board that prints CSV over Wi-Fi, too). A UDP port looks like a pyserial one to the reader:
``in_waiting``, ``read(n)`` waiting up to ``timeout`` for the first byte, ``write``, ``close``.
"""

from __future__ import annotations

import re
import select
import socket

import serial

_UDP = re.compile(r"^(udpin|udpout|udp):(.+):(\d+)$")
_TCP = re.compile(r"^tcp:(.+):(\d+)$")
#: a datagram's bytes waiting at most (a reader that stops reading loses the oldest beyond)
MAX_BUFFER = 1 << 20


def is_network(url: str) -> bool:
    """A port that is no path on this host (nothing to check for existence)."""
    return "://" in url or bool(_UDP.match(url) or _TCP.match(url))


class UdpPort:
    """A UDP socket as a serial-like port (see the module)."""

    def __init__(self, mode: str, host: str, port: int, timeout: float | None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.peer: tuple[str, int] | None = None
        if mode == "udpout":
            self.peer = (host, port)
        else:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, port))
        self.listening = mode != "udpout"
        self.timeout = timeout
        self._buf = bytearray()
        self.dropped_bytes = 0

    def _pull(self, wait: float) -> None:
        if wait > 0 and not self._buf:
            ready, _, _ = select.select([self.sock], [], [], wait)
            if not ready:
                return
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:  # an ICMP error for what we sent: nobody there yet
                continue
            if self.listening:
                self.peer = addr
            self._buf += data
            if len(self._buf) > MAX_BUFFER:
                cut = len(self._buf) - MAX_BUFFER
                self.dropped_bytes += cut
                del self._buf[:cut]

    @property
    def in_waiting(self) -> int:
        self._pull(0)
        return len(self._buf)

    def read(self, n: int = 1) -> bytes:
        if not self._buf:
            self._pull(self.timeout or 0)
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def write(self, data: bytes) -> int:
        if self.peer is None:
            return 0  # nobody has sent yet: nowhere to answer
        try:
            return self.sock.sendto(data, self.peer)
        except (BlockingIOError, ConnectionRefusedError):
            return 0

    def close(self) -> None:
        self.sock.close()


def open_port(url: str, baud: int, timeout: float, write_timeout: float | None = None):
    """The port for ``url``: one of the forms above, else pyserial's (a device, a pty, a
    pyserial URL)."""
    m = _UDP.match(url)
    if m:
        mode = "udpin" if m.group(1) == "udp" else m.group(1)
        return UdpPort(mode, m.group(2), int(m.group(3)), timeout)
    m = _TCP.match(url)
    if m:
        url = f"socket://{m.group(1)}:{m.group(2)}"
    return serial.serial_for_url(url, baudrate=baud, timeout=timeout,
                                 write_timeout=write_timeout)
