"""``triax bench codec``: the Python per sample beyond the compiled filter, where the hot path
runs it — an estimator, the evaluator, the recorder — and the wire encodings measured.

Each row runs a service's own code on real payloads, no bus: the estimator's
(:class:`~triax.services.estimate.service.EstimatorCore`: decode an ImuBatch, estimate, encode
the AttitudeBatch) less the filter's ``run()`` on the same samples (the compiled part); the
evaluator's (decode the reference and six variants' estimates, pair, score, encode the error
stream); the recorder's (:class:`~triax.services.evaluate.recorder.RecorderCore`: the receive
path and the MCAP write of every stream, zstd, into a temporary file). CPU time of this
process (``time.process_time``: a shared machine's other load counts less than in wall
time), the best of ``--repeats``, per sample, at batch sizes 1 … 128. Targets (issue 17):
≤ 0.5 µs in an estimator, ≤ 1 µs in the evaluator and in the recorder.

The encodings table: one ImuBatch per size, decoded with every check and encoded — the
pydantic model's JSON (``model_validate_json`` / ``model_dump_json``), the stdlib's JSON into
numpy without checks, and the CDR codec (:mod:`triax.schemas.codec`) — µs per sample.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

SIZES = (1, 8, 32, 128)
TARGETS_US = {"estimator": 0.5, "evaluator": 1.0, "recorder": 1.0}
VARIANTS = ("madgwick", "ekf_quaternion", "ekf_dcm", "ekf_dcm_ext", "gauss_newton", "eskf")


def _cpu_us(work: Callable[[], None], repeats: int) -> float:
    """The best CPU time of ``work`` over ``repeats`` runs, µs."""
    best = float("inf")
    for _ in range(repeats):
        t = time.process_time()
        work()
        best = min(best, time.process_time() - t)
    return best * 1e6


def _stream(n: int, rate_hz: float = 1000.0):
    """``n`` samples of the simulated rig: IMU and reference messages."""
    from triax.services.ingest.sim import simulate

    return simulate("TN2-XYZ", rate_hz=rate_hz, duration_s=n / rate_hz)


def _imu_batches(sim, size: int, rig: str = "bench"):
    from triax.schemas import ImuSample, codec

    n = len(sim.t_s) // size * size
    out = []
    for i in range(0, n, size):
        sl = slice(i, i + size)
        cols = codec.columns(
            ImuSample, rig, seq=np.arange(i, i + size),
            t_device_ns=np.round(sim.t_s[sl] * 1e9).astype(np.int64),
            t_host_ns=np.full(size, time.time_ns()), gyr_rad_s=sim.gyr[sl],
            acc_m_s2=sim.acc[sl], mag_gauss=sim.mag[sl])
        out.append(codec.encode(cols))
    return out


def estimator_us(size: int, samples: int, repeats: int, variant: str = "madgwick") -> dict:
    """An estimator's Python per sample: decode, estimate, encode, less the filter's run()."""
    from triax.schemas import ImuSample, codec
    from triax.services.estimate import make_filter
    from triax.services.estimate.service import EstimatorCore

    sim = _stream(samples)
    payloads = _imu_batches(sim, size)
    n = len(payloads) * size

    def service() -> None:
        core = EstimatorCore(variant, "bench", 1000.0)
        for p in payloads:
            cols = codec.decode(p, ImuSample)
            out = core.process_batch(cols, np.full(len(cols), time.perf_counter_ns()))
            codec.encode(out)

    def compiled() -> None:
        f = make_filter(variant, 1000.0, None, frame="NED")
        gyr, acc, mag = sim.gyr[:n], sim.acc[:n], sim.mag[:n]
        if size < 16:  # what the core does with a small batch: update() sample by sample
            for i in range(n):
                f.update(gyr[i], acc[i], mag[i], dt=1e-3)
        else:
            for i in range(0, n, size):
                f.run(gyr[i:i + size], acc[i:i + size], mag[i:i + size], rate_hz=1000.0)

    service()  # compile / warm
    compiled()
    total = _cpu_us(service, repeats) / n
    filt = _cpu_us(compiled, repeats) / n
    return {"total_us": total, "filter_us": filt, "python_us": max(0.0, total - filt)}


def evaluator_us(size: int, samples: int, repeats: int) -> dict:
    """The evaluator's Python per estimate: decode the reference and every variant's
    estimates, pair, score, make and encode the error stream."""
    from triax.conventions import quat_to_euler
    from triax.schemas import AttitudeEstimate, ReferenceAttitude, codec
    from triax.services.evaluate.live import EvaluatorConfig, EvaluatorCore

    sim = _stream(samples)
    n = len(sim.t_s) // size * size
    q = sim.quat_table[:n]
    e = quat_to_euler(q)
    t = np.round(sim.t_s[:n] * 1e9).astype(np.int64)
    refs, ests = [], []
    for i in range(0, n, size):
        sl = slice(i, i + size)
        seq = np.arange(i, i + size)
        refs.append(codec.encode(codec.columns(
            ReferenceAttitude, "bench", seq=seq, t_device_ns=t[sl], t_host_ns=t[sl],
            quat_wxyz=q[sl], euler_rad=e[sl], source="turntable-encoders")))
        ests.append([codec.encode(codec.columns(
            AttitudeEstimate, "bench", variant=v, seq=seq, t_device_ns=t[sl],
            t_host_ns=t[sl], quat_wxyz=q[sl], euler_rad=e[sl], input_seq=seq,
            input_t_device_ns=t[sl], input_t_host_ns=t[sl], latency_s=np.zeros(size)))
            for v in VARIANTS])

    def service() -> None:
        core = EvaluatorCore(EvaluatorConfig(rig="bench"))
        for k, r in enumerate(refs):
            core.add_reference_batch(codec.decode(r, ReferenceAttitude))
            for p in ests[k]:
                core.add_estimate_batch(codec.decode(p, AttitudeEstimate))
            if k % 20 == 0:  # the service's error stream, every 20 ms at 1 kHz
                core.flush()
                for batches in core.take_errors().values():
                    for b in batches:
                        codec.encode(b)
        core.flush()
        core.all_stats()

    service()
    total = _cpu_us(service, repeats) / (n * len(VARIANTS))
    return {"total_us": total, "filter_us": 0.0, "python_us": total}


def recorder_us(size: int, samples: int, repeats: int) -> dict:
    """The recorder's Python per sample: the receive path and the MCAP write of the IMU,
    encoder, reference and six estimate streams."""
    from triax.conventions import quat_to_euler
    from triax.schemas import AttitudeEstimate, EncoderSample, ReferenceAttitude, codec, keys
    from triax.services.evaluate.recorder import RecorderCore, RotatingLog

    sim = _stream(samples)
    imu = _imu_batches(sim, size)
    n = len(imu) * size
    q = sim.quat_table[:n]
    e = quat_to_euler(q)
    t = np.round(sim.t_s[:n] * 1e9).astype(np.int64)
    items: list[tuple[str, bytes]] = []
    for k, i in enumerate(range(0, n, size)):
        sl = slice(i, i + size)
        seq = np.arange(i, i + size)
        items.append((keys.imu("bench"), imu[k]))
        items.append((keys.encoder("bench"), codec.encode(codec.columns(
            EncoderSample, "bench", seq=seq, t_device_ns=t[sl], t_host_ns=t[sl],
            counts=np.zeros((size, 3)), counts_unwrapped=np.zeros((size, 3)),
            angles_rad=e[sl]))))
        items.append((keys.reference("bench"), codec.encode(codec.columns(
            ReferenceAttitude, "bench", seq=seq, t_device_ns=t[sl], t_host_ns=t[sl],
            quat_wxyz=q[sl], euler_rad=e[sl], source="turntable-encoders"))))
        for v in VARIANTS:
            items.append((keys.attitude("bench", v), codec.encode(codec.columns(
                AttitudeEstimate, "bench", variant=v, seq=seq, t_device_ns=t[sl],
                t_host_ns=t[sl], quat_wxyz=q[sl], euler_rad=e[sl], input_seq=seq,
                input_t_device_ns=t[sl], input_t_host_ns=t[sl],
                latency_s=np.zeros(size)))))

    def service() -> None:
        with tempfile.TemporaryDirectory(prefix="triax-bench-codec-") as tmp:
            log = RotatingLog(Path(tmp))
            core = RecorderCore(log)
            now = time.time_ns()
            for key, payload in items:
                core.handle(key, payload, now)
            log.close()

    service()
    total = _cpu_us(service, repeats) / (n * (3 + len(VARIANTS)))
    return {"total_us": total, "filter_us": 0.0, "python_us": total}


def encodings_us(size: int, repeats: int) -> dict[str, float]:
    """One ImuBatch of ``size`` samples, decoded with its checks and encoded, per sample."""
    from triax.schemas import ImuBatch, ImuSample, codec

    sim = _stream(max(size, 16))
    payload = _imu_batches(sim, size)[0]
    cols = codec.decode(payload, ImuSample)
    batch = cols.batch()
    text = batch.model_dump_json()
    k = max(1, 2000 // size)

    def loop(f):
        def run() -> None:
            for _ in range(k):
                f()
        return _cpu_us(run, repeats) / (k * size)

    def stdlib_json() -> None:
        d = json.loads(text)
        for name in ("seq", "t_device_ns", "t_host_ns", "gyr_rad_s", "acc_m_s2", "mag_gauss"):
            np.asarray(d[name])

    return {
        "pydantic JSON decode": loop(lambda: ImuBatch.model_validate_json(text)),
        "pydantic JSON encode": loop(batch.model_dump_json),
        "stdlib JSON → numpy, no checks": loop(stdlib_json),
        "CDR codec decode (checked)": loop(lambda: codec.decode(payload, ImuSample)),
        "CDR codec encode": loop(lambda: codec.encode(cols)),
    }


def format_tables(rows: dict, enc: dict) -> str:
    out = [f"{'µs per sample (CPU)':28s}" + "".join(f"{f'batch {s}':>12s}" for s in SIZES)
           + f"{'target':>9s}"]
    for name, per_size in rows.items():
        out.append(f"{name + ' python':28s}" + "".join(
            f"{per_size[s]['python_us']:12.2f}" for s in SIZES) + f"{TARGETS_US[name]:9.2f}")
        if name == "estimator":
            out.append(f"{'  (compiled filter)':28s}" + "".join(
                f"{per_size[s]['filter_us']:12.2f}" for s in SIZES))
    out.append("")
    out.append(f"{'ImuBatch, µs per sample':32s}" + "".join(f"{f'batch {s}':>12s}"
                                                           for s in SIZES))
    for name in next(iter(enc.values())):
        out.append(f"{name:32s}" + "".join(f"{enc[s][name]:12.2f}" for s in SIZES))
    return "\n".join(out)


def bench_codec(samples: int = 4096, repeats: int = 5) -> dict:
    rows = {"estimator": {}, "evaluator": {}, "recorder": {}}
    enc = {}
    for size in SIZES:
        rows["estimator"][size] = estimator_us(size, samples, repeats)
        rows["evaluator"][size] = evaluator_us(size, samples, repeats)
        rows["recorder"][size] = recorder_us(size, samples, repeats)
        enc[size] = encodings_us(size, repeats)
    return {"rows": rows, "encodings": enc}


def cmd_bench_codec(args) -> int:
    import os

    load = os.getloadavg()
    print(f"triax bench codec: load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on "
          f"{os.cpu_count()} cores; {args.samples} samples, best of {args.repeats}",
          flush=True)
    result = bench_codec(args.samples, args.repeats)
    print(format_tables(result["rows"], result["encodings"]))
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"rows": {k: {str(s): v for s, v in r.items()} for k, r in result["rows"].items()},
             "encodings": {str(s): v for s, v in result["encodings"].items()}}, indent=2)
            + "\n")
    big = result["rows"]
    ok = all(big[name][128]["python_us"] <= TARGETS_US[name] for name in TARGETS_US)
    return 0 if ok else 1
