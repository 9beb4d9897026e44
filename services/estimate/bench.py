"""``triax bench filters``: cost per sample of every variant, beside VQF measured in the same run.

Timings are the best of several repeats (the machine is shared and noisy; the minimum is the
least disturbed run), and the ratio to VQF's C++ ``updateBatch`` is what to compare across
machines.
"""

from __future__ import annotations

import time

import numpy as np

from triax.conventions import GRAVITY_M_S2, quat_from_rotvec, quat_multiply, quat_to_matrix

from . import VARIANTS, make_filter


def synthetic_motion(n: int, rate_hz: float, seed: int = 0):
    """Smooth random rotation with consistent accel/mag readings (NED), for timing only."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    # low-passed random rates, ~1 rad/s
    raw = rng.standard_normal((n, 3))
    k = np.exp(-dt / 0.5)
    gyr = np.empty((n, 3))
    acc_state = np.zeros(3)
    for i in range(n):
        acc_state = k * acc_state + (1 - k) * raw[i] * 20.0
        gyr[i] = acc_state
    q = np.empty((n, 4))
    q[0] = [1.0, 0.0, 0.0, 0.0]
    steps = quat_from_rotvec(gyr * dt)
    for i in range(1, n):
        q[i] = quat_multiply(q[i - 1], steps[i - 1])
    rt = np.transpose(quat_to_matrix(q), (0, 2, 1))
    acc = rt @ np.array([0.0, 0.0, -GRAVITY_M_S2]) + 0.05 * rng.standard_normal((n, 3))
    mag = rt @ np.array([0.2, 0.0, 0.45]) + 0.002 * rng.standard_normal((n, 3))
    return gyr + 0.002 * rng.standard_normal((n, 3)), acc, mag


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def bench_filters(names, n: int = 60_000, rate_hz: float = 285.714, repeats: int = 5,
                  update_calls: int = 5_000, with_vqf: bool = True) -> dict:
    gyr, acc, mag = synthetic_motion(n, rate_hz)
    result: dict = {"samples": n, "rate_hz": rate_hz, "filters": {}, "peers": {}}
    for name in names:
        make_filter(name, rate_hz).run(gyr[:100], acc[:100], mag[:100])  # compile
        batch = _best(lambda name=name: make_filter(name, rate_hz).run(gyr, acc, mag), repeats)
        f = make_filter(name, rate_hz)
        f.run(gyr[:1000], acc[:1000], mag[:1000])

        def calls(f=f):
            for i in range(update_calls):
                f.update(gyr[i], acc[i], mag[i])

        upd = _best(calls, repeats)
        result["filters"][name] = {
            "batch_us_per_sample": batch / n * 1e6,
            "update_us": upd / update_calls * 1e6,
        }
    if with_vqf:
        try:
            import vqf
        except ModuleNotFoundError:
            result["peers"]["vqf"] = None
        else:
            g, a, m = (np.ascontiguousarray(x) for x in (gyr, acc, mag))
            t = _best(lambda: vqf.VQF(1.0 / rate_hz).updateBatch(g, a, m), repeats)
            result["peers"]["vqf"] = {"batch_us_per_sample": t / n * 1e6}
    return result


def format_table(result: dict) -> str:
    vqf = (result["peers"].get("vqf") or {}).get("batch_us_per_sample")
    lines = [
        f"{result['samples']} samples at {result['rate_hz']:.1f} Hz, best of repeats",
        f"{'filter':16s} {'batch µs/sample':>16s} {'÷ vqf':>8s} {'update() µs':>12s}",
    ]
    for name, r in result["filters"].items():
        ratio = f"{r['batch_us_per_sample'] / vqf:8.2f}" if vqf else f"{'—':>8s}"
        lines.append(f"{name:16s} {r['batch_us_per_sample']:16.3f} {ratio} {r['update_us']:12.2f}")
    if vqf:
        lines.append(f"{'vqf (C++)':16s} {vqf:16.3f} {1.0:8.2f} {'':>12s}")
    else:
        lines.append("vqf not installed (pip install 'triax[peers]'): no ratio")
    return "\n".join(lines)


def default_names() -> list[str]:
    return list(VARIANTS)
