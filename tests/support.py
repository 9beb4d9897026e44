"""Helpers shared by the tests that start processes and Zenoh sessions."""

from __future__ import annotations

import socket
import sys
import time
from pathlib import Path

_HANDED_OUT: set[int] = set()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (:func:`free_ports`)."""
    return free_ports(1)[0]


def wait_for(cond, timeout: float = 10.0, poll_s: float = 0.02) -> bool:
    """Poll ``cond()`` until it is true or ``timeout`` seconds have passed; its last value."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(poll_s)
    return bool(cond())


def wait_reports(seq_of, services, n: int = 2, timeout: float = 20.0) -> bool:
    """Until each of ``services`` has sent ``n`` more health reports than now (``seq_of(s)``:
    the seq of its latest report, None before one): so many rounds of its loop have run —
    on a loaded host too, where a fixed sleep may not cover them."""
    start = {s: seq_of(s) for s in services}

    def advanced(s) -> bool:
        seq = seq_of(s)
        return seq is not None and (start[s] is None or seq >= start[s] + n)

    return wait_for(lambda: all(advanced(s) for s in services), timeout)


def collect_lines(stream, lines: list[str] | None = None):
    """``(lines, thread)``: a daemon thread appends each line of ``stream`` (a process's
    text stdout) to ``lines`` as it comes, until the stream ends."""
    import threading

    lines = [] if lines is None else lines
    thread = threading.Thread(target=lambda: lines.extend(stream), daemon=True)
    thread.start()
    return lines, thread


def free_ports(n: int) -> list[int]:
    """``n`` different TCP ports on 127.0.0.1 that nothing listens on right now, none given to
    this process before: all bound at once (one at a time, the system may hand a port it just
    freed out again), and drawn again while any was handed out already (two services of one
    test would be told the same one)."""
    import contextlib

    while True:
        with contextlib.ExitStack() as stack:
            socks = [stack.enter_context(socket.socket()) for _ in range(n)]
            for s in socks:
                s.bind(("127.0.0.1", 0))
            ports = [s.getsockname()[1] for s in socks]
        if not _HANDED_OUT.intersection(ports):
            _HANDED_OUT.update(ports)
            return ports


def up_ports() -> dict[str, int]:
    """A free port for each of ``triax up``'s port flags (never the defaults), no two alike."""
    from triax.compose import PORTS

    return dict(zip([p.flag for p in PORTS], free_ports(len(PORTS)), strict=True))


def up_port_args() -> list[str]:
    return [x for f, p in up_ports().items() for x in (f, str(p))]


def stop_processes(procs, timeout: float = 10.0) -> None:
    """SIGTERM every process, then wait for each (SIGKILL after ``timeout`` seconds)."""
    import subprocess

    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()


def triax_cmd(*args: str) -> list[str]:
    """The command line of ``triax ARGS`` with this interpreter."""
    return [sys.executable, "-m", "triax.cli", *args]


class UpRun:
    """A `triax up` process on ports of its own, its output collected line by line."""

    def __init__(self, out, rig: str, *args: str, ports: dict[str, int] | None = None,
                 cwd=None, command: list[str] | None = None):
        import subprocess

        self.ports = ports or up_ports()
        argv = (command or triax_cmd())[:] + [
            "up", "--rig", rig, "--out", str(out), *args,
            *(x for f, p in self.ports.items() for x in (f, str(p)))]
        self.rig = rig
        self.out = out
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, cwd=cwd)
        self.lines, self._reader = collect_lines(self.proc.stdout)

    @property
    def text(self) -> str:
        return "".join(self.lines)

    @property
    def bus_port(self) -> int:
        return self.ports["--bus-port"]

    def wait_running(self, timeout: float = 300) -> str:
        """Until every service runs; the run id."""
        import re

        assert wait_for(lambda: "services running" in self.text or self.proc.poll() is not None,
                        timeout), self.text[-3000:]
        assert self.proc.poll() is None, self.text[-3000:]
        m = re.search(r"triax up: run (\S+):", self.text)
        return m.group(1) if m else ""

    def watch(self, run_id: str, max_age_s: float | None = None) -> RunWatch:
        """The run's services' health, from a client session on its bus (close it)."""
        return RunWatch(self, run_id, max_age_s)

    def pid(self, service: str, nth: int = -1) -> int:
        import re

        return [int(m) for m in re.findall(rf"{re.escape(service)} \| started \(pid (\d+)\)",
                                           self.text)][nth]

    def stop(self, timeout: float = 120) -> int:
        import signal

        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            code = self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
        self._reader.join(timeout=5)
        return code


class RunWatch:
    """A client session on a `triax up` run's bus (``endpoint``, ``bus``) and a HealthWatch of
    its rig and run; each service's latest health — None before one, or older than
    ``max_age_s`` when given."""

    def __init__(self, up: UpRun, run_id: str, max_age_s: float | None = None) -> None:
        from triax.bus import BusSettings, open_bus
        from triax.status import HealthWatch

        self.up, self.run_id, self.max_age_s = up, run_id, max_age_s
        self.endpoint = f"tcp/127.0.0.1:{up.bus_port}"
        self.bus = open_bus(BusSettings(connect=(self.endpoint,), mode="client",
                                        run_id=run_id))
        self.watch = HealthWatch(self.bus, up.rig, run_id)

    def health(self, service: str):
        seen = self.watch.snapshot().get((self.run_id, service))
        if seen is None or (self.max_age_s is not None
                            and time.monotonic() - seen.at > self.max_age_s):
            return None
        return seen.msg

    def counter(self, service: str, name: str) -> int:
        """A counter of its latest health (0 when absent from it; −1 without health)."""
        h = self.health(service)
        return -1 if h is None else h.counters.get(name, 0)

    def seq(self, service: str) -> int | None:
        h = self.health(service)
        return None if h is None else h.seq

    def close(self) -> None:
        self.watch.close()
        self.bus.close()


def run_up(argv: list[str], timeout: float):
    """``subprocess.run`` for a `triax up` command line: on a timeout the run is stopped with
    SIGTERM (it stops its services; a SIGKILL would orphan them), then the timeout is raised."""
    import subprocess

    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.terminate()
        try:
            proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        raise
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


ATTACKER = Path(__file__).resolve().parent / "attacker.py"


def attack_payload(message) -> tuple[bytes, str]:
    """A message as bytes on the bus and the encoding that names it — the one place tests
    make wire payloads for a hostile publisher (our public encoder, as an attacker could)."""
    from triax.bus import encoding_text, is_data

    schema = type(message).BATCH if is_data(type(message)) else type(message)
    return wire(message), encoding_text(schema)


def attack(endpoint: str, steps: list[tuple[str, object, int]], tmp, *, auth: str | None = None,
           interval_s: float = 0.01, timeout: float = 60):
    """Run :file:`attacker.py` — a separate process with plain ``zenoh`` — putting each
    ``(key, message, repeat)`` of ``steps``; the finished process."""
    import json
    import subprocess

    plan = []
    for key, message, repeat in steps:
        payload, encoding = attack_payload(message)
        plan.append({"key": key, "encoding": encoding, "payload_hex": payload.hex(),
                     "repeat": repeat, "interval_s": interval_s})
    plan_file = Path(tmp) / f"plan-{time.monotonic_ns()}.json"
    plan_file.write_text(json.dumps(plan))
    argv = [sys.executable, "-I", str(ATTACKER), endpoint, str(plan_file)]
    if auth:
        argv += ["--auth", auth]
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout)


def decode_with_schema(schema_name: str, schema_encoding: str, schema_data: bytes,
                       payload: bytes) -> dict:
    """A message decoded against the schema its channel declares, as Foxglove would: protobuf
    through the FileDescriptorSet, JSON validated against its JSON Schema, CDR through its
    ros2msg definitions by mcap-ros2-support's decoder (fields as a dict; the rows of a
    batch under ``samples``). Raises when the payload does not match."""
    import json

    if schema_encoding == "protobuf":
        from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory

        fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
        pool = descriptor_pool.DescriptorPool()
        for f in fds.file:
            pool.Add(f)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
        msg = cls.FromString(payload)
        return json_format.MessageToDict(msg, preserving_proto_field_name=True,
                                         always_print_fields_with_no_presence=True)
    if schema_encoding == "jsonschema":
        import jsonschema

        doc = json.loads(payload)
        jsonschema.validate(doc, json.loads(schema_data))
        return doc
    if schema_encoding == "ros2msg":
        from mcap_ros2._dynamic import generate_dynamic

        decoded = generate_dynamic(schema_name, schema_data.decode())[schema_name](payload)
        doc = {k: getattr(decoded, k) for k in decoded.__slots__}
        doc["samples"] = [{k: getattr(r, k) for k in r.__slots__} for r in doc["samples"]]
        return doc
    raise ValueError(f"unknown schema encoding {schema_encoding!r}")


def wire(msg) -> bytes:
    """The bytes the bus carries for ``msg``: a data stream's sample as a batch of one in the
    wire codec (CDR), anything else its JSON."""
    from triax.schemas import codec

    from triax.bus import is_data

    if is_data(type(msg)):
        return codec.encode(codec.from_messages([msg]))
    return msg.to_json()


def write_json_recording(path, items) -> None:
    """A recording as triax wrote them before the wire codec — every message JSON on a
    ``jsonschema`` channel per key and schema, single messages and JSON batches — written
    with the ``mcap`` library directly (not with triax's writer). ``items``: (key, pydantic
    message or batch, log time ns[, the bytes to write instead of its JSON])."""
    import json

    from mcap.writer import CompressionType, Writer
    from triax.schemas.base import Batch

    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="triax 0.1.0 (JSON)")
        schemas: dict[str, int] = {}
        channels: dict[tuple[str, str], int] = {}
        for key, msg, log_ns, *data in items:
            name = msg.SCHEMA_NAME
            if name not in schemas:
                js = msg.json_schema()
                if isinstance(msg, Batch):
                    js["$id"] = f"{name}/1"  # the JSON batches were version 1
                schemas[name] = w.register_schema(name, "jsonschema",
                                                  json.dumps(js, sort_keys=True).encode())
            ch = channels.get((key, name))
            if ch is None:
                ch = channels[(key, name)] = w.register_channel(key, "json", schemas[name],
                                                                {"key": key})
            seq = msg.seq[0] if isinstance(msg, Batch) else getattr(msg, "seq", 0)
            w.add_message(ch, log_time=log_ns,
                          data=data[0] if data else msg.model_dump_json().encode(),
                          publish_time=log_ns, sequence=seq)
        w.finish()
