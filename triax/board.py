"""``triax board``: the reference firmware's emulated board (``firmware/``, ``SENSOR=emulated``)
on QEMU's ``netduinoplus2`` machine (an STM32F405), its USART1 on a TCP port or a pty — the
same byte stream ``triax sim`` serves, made by the board's own code, with the board's own
estimate (frame 0x03, variant ``board``) in it. ``triax up --board qemu`` runs it in place of
the simulator.

The image is built on demand (``make -C firmware SENSOR=emulated``: Debian's
``gcc-arm-none-eabi`` and ``libnewlib-arm-none-eabi``); the scenario, seed and rate go to the
board through QEMU's generic loader into its boot configuration (``main.c``), so one image
serves every scenario. docs/firmware.md says what the emulation covers.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import os
import re
import select
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"
IMAGE = FIRMWARE / "build" / "emulated" / "triax-fw.elf"
QEMU = "qemu-system-arm"
MACHINE = "netduinoplus2"
BOOT_CONFIG_ADDR = 0x2001FF00  # fw_boot_config_t in board/stm32f405/main.c
BOOT_MAGIC = 0x54524958
INSTALL_HINT = ("apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm "
                "(Debian)")


def build_image(quiet: bool = True) -> str | None:
    """``make -C firmware SENSOR=emulated`` (nothing to do when the image is current), one
    build at a time on this checkout; the problem, or None."""
    if not (FIRMWARE / "Makefile").is_file():
        return f"no firmware sources at {FIRMWARE} (triax board runs from a source checkout)"
    for tool in ("make", "arm-none-eabi-gcc"):
        if shutil.which(tool) is None:
            return f"{tool} not found to build the board image: {INSTALL_HINT}"
    (FIRMWARE / "build").mkdir(exist_ok=True)
    with open(FIRMWARE / "build" / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        r = subprocess.run(["make", "-s", "-C", str(FIRMWARE), "SENSOR=emulated"],
                           capture_output=True, text=True)
    if r.returncode != 0:
        tail = (r.stderr or r.stdout).strip().splitlines()[-3:]
        return "building the board image failed: " + " | ".join(tail)
    if not quiet:
        print(r.stdout, end="", file=sys.stderr)
    return None


def scenario_index(name: str) -> int:
    """The scenario's index in the firmware's table (generated from sim.SCENARIOS, in order)."""
    from triax.services.ingest.sim import SCENARIOS

    return list(SCENARIOS).index(name)


def qemu_argv(serial: str, scenario: str, rate_hz: float, seed: int, duration_s: float,
              image: Path = IMAGE) -> list[str]:
    """QEMU's command line: the image, USART1 on ``serial`` (a QEMU chardev), the boot
    configuration written into the board's RAM by the generic loader."""
    words = (BOOT_MAGIC, scenario_index(scenario), seed & 0xFFFFFFFF,
             int(round(rate_hz * 1000)), max(1, int(round(duration_s))))
    loaders = [x for i, w in enumerate(words) for x in (
        "-device", f"loader,addr={BOOT_CONFIG_ADDR + 4 * i:#x},data={w:#x},data-len=4")]
    return [QEMU, "-M", MACHINE, "-nographic", "-monitor", "none", "-serial", serial,
            "-kernel", str(image), *loaders]


def check_board(args) -> str | None:
    """What keeps ``triax board`` from starting: its inputs, QEMU, the image (built here)."""
    from triax.runner import port_free_error

    if not (args.pty or args.tcp is not None):
        return "one of --pty or --tcp is required"
    if not (1.0 <= args.rate <= 2000.0) or not args.duration > 0:
        return "--rate must be within 1 … 2000 Hz and --duration positive"
    if shutil.which(QEMU) is None:
        return f"{QEMU} not found: {INSTALL_HINT}"
    if args.tcp is not None:
        problem = port_free_error(args.host, args.tcp, "--tcp")
        if problem:
            return problem
    return build_image()


def cmd_board(args) -> int:
    from triax.runner import on_stop_signals

    stop = threading.Event()
    on_stop_signals(stop.set)
    problem = check_board(args)
    if problem:
        print(f"triax board: {problem}", file=sys.stderr)
        return 2
    where = f"a pty ({args.pty})" if args.pty else f"tcp {args.host}:{args.tcp}"
    print(f"triax board: {args.scenario} at {args.rate:g} Hz on QEMU {MACHINE} "
          f"({IMAGE.relative_to(FIRMWARE.parent)}), USART1 on {where}, for {args.duration:g} s"
          + (" from the first connection" if args.tcp is not None else ""),
          file=sys.stderr, flush=True)
    if args.pty:
        proc = _start_qemu("pty", args)
        stop.wait(args.duration)
        return _finish(proc)
    return _serve_tcp(args, stop)


def _start_qemu(serial: str, args) -> subprocess.Popen:
    proc = subprocess.Popen(qemu_argv(serial, args.scenario, args.rate, args.seed,
                                      args.duration),
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    threading.Thread(target=_relay, args=(proc, args), daemon=True).start()
    return proc


def _finish(proc: subprocess.Popen) -> int:
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    return 0 if proc.returncode in (0, -15) else 1


def _serve_tcp(args, stop: threading.Event) -> int:
    """Listen on --tcp; at the first client, boot the board (QEMU on a unix socket of its own)
    and pass its bytes on to whichever client is connected — none for a while drops them, as
    an unplugged cable would — until --duration has passed since the boot."""
    srv = socket.create_server((args.host, args.tcp))
    srv.settimeout(0.2)
    print(f"socket://{args.host}:{args.tcp}", flush=True)
    client = None
    while client is None and not stop.is_set():
        with contextlib.suppress(TimeoutError):
            client, _ = srv.accept()
    if client is None:
        srv.close()
        return 0
    with tempfile.TemporaryDirectory(prefix="triax-board-") as tmp:
        path = os.path.join(tmp, "usart1")
        proc = _start_qemu(f"unix:{path},server=on,wait=on", args)
        board = _connect_unix(path, proc, stop)
        deadline = time.monotonic() + args.duration
        try:
            while board is not None and not stop.is_set() and time.monotonic() < deadline:
                client = _pump(srv, board, client)
                if client is False:  # the board's end closed: QEMU is gone
                    client = None
                    break
        finally:
            for s in (board, client, srv):
                if s is not None:
                    s.close()
        return _finish(proc)


def _connect_unix(path: str, proc: subprocess.Popen, stop: threading.Event):
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline and proc.poll() is None and not stop.is_set():
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.connect(path)
            return s
        except OSError:
            s.close()
            time.sleep(0.05)
    return None


def _pump(srv: socket.socket, board: socket.socket, client):
    """One round of the relay; the client now (None: none connected; False: the board
    closed)."""
    watch = [board, srv] + ([client] if client is not None else [])
    ready, _, _ = select.select(watch, [], [], 0.2)
    if srv in ready:
        new, _ = srv.accept()
        if client is not None:
            client.close()
        client = new
    if client is not None and client in ready:
        data = b""
        with contextlib.suppress(OSError):
            data = client.recv(4096)
        if data:
            board.sendall(data)  # the board's USART1 RX (unused by the firmware)
        else:
            client.close()
            client = None
    if board in ready:
        data = board.recv(65536)
        if not data:
            return False
        if client is not None:
            try:
                client.sendall(data)
            except OSError:
                client.close()
                client = None
    return client


def _relay(proc: subprocess.Popen, args) -> None:
    """QEMU's own output to stderr; its pty's path to the --pty link."""
    for line in proc.stdout:
        m = re.search(r"char device redirected to (\S+)", line)
        if m and args.pty:
            link = Path(args.pty)
            link.unlink(missing_ok=True)
            link.symlink_to(m.group(1))
            print(str(link), flush=True)
        print(f"triax board: qemu: {line.rstrip()}", file=sys.stderr, flush=True)


def as_board_service(sim):
    """The compose file's simulator service turned into the emulated board: the same flags
    (scenario, rate, duration, port, host), ``triax board`` instead of ``triax sim``."""
    command = list(sim.command)
    if command[:2] != ["triax", "sim"]:
        raise SystemExit("triax up --board qemu: the compose file's sim service is not "
                         "'triax sim …'")
    keep = {"--scenario", "--rate", "--duration", "--tcp", "--host", "--seed", "--pty"}
    flags = command[2:]
    out = ["triax", "board"]
    for flag, value in zip(flags[0::2], flags[1::2], strict=False):
        if flag in keep:
            out += [flag, value]
    return replace(sim, command=out)


def register(sub) -> None:
    from triax.services.ingest.sim import SCENARIOS

    p = sub.add_parser(
        "board", help="the reference firmware's emulated board on QEMU (its stream on TCP)",
        description="Run the reference firmware (firmware/, SENSOR=emulated: the TN2 turntable "
        "profile in place of the ADIS16405 and the encoders) on QEMU's netduinoplus2 "
        "STM32F405, its USART1 on a TCP port (QEMU waits for the first client, as triax sim "
        "streams once ingest connects) or a pty. The stream carries the IMU, encoder and the "
        "board's own estimate frames (docs/wire-protocol.md). The image is built first if it "
        "is missing or stale (make -C firmware SENSOR=emulated). Stops after --duration.")
    p.add_argument("--scenario", default="TN2-XYZ", choices=list(SCENARIOS),
                   help="turntable profile (triax sim --list)")
    p.add_argument("--rate", type=float, default=100.0, help="sample rate, Hz (1 … 2000)")
    p.add_argument("--duration", type=float, default=3600.0,
                   help="stop after this long, s (TN2-M's magnet window is part of it)")
    p.add_argument("--seed", type=int, default=1, help="the board's noise seed")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--tcp", metavar="PORT", type=int, help="serve USART1 on a TCP port")
    out.add_argument("--pty", metavar="LINK", help="USART1 on a pty, symlinked to LINK")
    p.add_argument("--host", default="127.0.0.1", help="TCP address to listen on")
    p.set_defaults(func=cmd_board, check=check_board)


def add_up_argument(up: argparse.ArgumentParser) -> None:
    """``triax up --board qemu``."""
    up.add_argument("--board", choices=("qemu",), help="run the reference firmware's emulated "
                    "board (triax board) as the rig instead of the simulator: the same "
                    "scenario, rate and port; its own estimate is scored as variant 'board'")
