"""``triax bench filters``: cost per sample of every variant, beside VQF measured in the same run.

Each repeat times every filter once, in turn (VQF among them), so that a slow spell of the shared
machine hits all of them alike; the table shows the median over the repeats and the ratio to
VQF of the same repeat (the median of those ratios), which is what to compare across machines:
``run()`` against VQF's C++ ``updateBatch``, and one ``update()`` call from Python against VQF's
``update()`` + ``getQuat9D()`` from Python (the same loop over the same rows). The spread
(min–max of the ratio) says how noisy the run was. Times are the thread's CPU time, so that time
spent waiting for a core of a shared machine is not counted. Also: ``run()`` on 10⁶ samples
(seconds) and the peak memory it allocates beyond its input (``tracemalloc``: NumPy's
allocations, i.e. the output arrays).
"""

from __future__ import annotations

import os
import platform
import statistics
import time
import tracemalloc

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


def _timed(fn) -> float:
    """CPU seconds of this thread: on a shared machine, the time the process waited for a core
    is not counted (wall time is, by the 10⁶-sample run)."""
    t0 = time.thread_time()
    fn()
    return time.thread_time() - t0


def _tile(x: np.ndarray, n: int) -> np.ndarray:
    return np.ascontiguousarray(np.resize(x, (n, 3)))


def _big_run(name: str, gyr, acc, mag, rate_hz: float, n: int, params=None) -> dict:
    g, a, m = _tile(gyr, n), _tile(acc, n), _tile(mag, n)
    f = make_filter(name, rate_hz, params)
    tracemalloc.start()
    t0 = time.perf_counter()
    f.run(g, a, m)
    t = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return {"samples": n, "seconds": t, "peak_mb": peak / 1e6}


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _vqf_calls(vqf, rate_hz: float, gyr, acc, mag, calls: int):
    v = vqf.VQF(1.0 / rate_hz)

    def run():
        for i in range(calls):
            v.update(gyr[i], acc[i], mag[i])
            v.getQuat9D()

    return run


def bench_filters(names, n: int = 60_000, rate_hz: float = 285.714, repeats: int = 5,
                  update_calls: int = 5_000, with_vqf: bool = True,
                  big_n: int = 1_000_000, progress=None, params: dict | None = None) -> dict:
    """Each variant of ``names`` timed (module docstring); ``params``: ``{variant: fields}``
    for those not to run on their defaults."""
    params = params or {}
    update_calls = min(update_calls, n)  # one update() per sample of the input, at most
    gyr, acc, mag = synthetic_motion(n, rate_hz)
    result: dict = {"samples": n, "rate_hz": rate_hz, "repeats": repeats,
                    "update_calls": update_calls, "cpu": _cpu_model(),
                    "load": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
                    "filters": {}, "peers": {},
                    "params": {k: v for k, v in params.items() if k in names}}
    vqf = None
    if with_vqf:
        try:
            import vqf
        except ModuleNotFoundError:
            result["peers"]["vqf"] = None
    g, a, m = (np.ascontiguousarray(x) for x in (gyr, acc, mag))
    updaters = {}
    for name in names:
        if progress is not None:
            VARIANTS[name].compile(progress)
        make_filter(name, rate_hz, params.get(name)).run(gyr[:100], acc[:100], mag[:100])
        f = make_filter(name, rate_hz, params.get(name))
        f.run(gyr[:1000], acc[:1000], mag[:1000])
        updaters[name] = f
    batch = {name: [] for name in names}
    upd = {name: [] for name in names}
    ratio = {name: [] for name in names}
    upd_ratio = {name: [] for name in names}
    vqf_t, vqf_u = [], []
    for _ in range(repeats):
        tv = _timed(lambda: vqf.VQF(1.0 / rate_hz).updateBatch(g, a, m)) if vqf else None
        tu = _timed(_vqf_calls(vqf, rate_hz, g, a, m, update_calls)) if vqf else None
        for name in names:
            tb = _timed(lambda name=name: make_filter(name, rate_hz, params.get(name))
                        .run(gyr, acc, mag))
            f = updaters[name]

            def calls(f=f):
                for i in range(update_calls):
                    f.update(gyr[i], acc[i], mag[i])

            tc = _timed(calls)
            batch[name].append(tb / n * 1e6)
            upd[name].append(tc / update_calls * 1e6)
            if tv:
                ratio[name].append(tb / tv)
                upd_ratio[name].append(tc / tu)
        if tv:
            vqf_t.append(tv / n * 1e6)
            vqf_u.append(tu / update_calls * 1e6)
    for name in names:
        r, u = ratio[name], upd_ratio[name]
        result["filters"][name] = {
            "batch_us_per_sample": statistics.median(batch[name]),
            "update_us": statistics.median(upd[name]),
            "ratio_vqf": statistics.median(r) if r else None,
            "ratio_vqf_min": min(r) if r else None,
            "ratio_vqf_max": max(r) if r else None,
            "update_ratio_vqf": statistics.median(u) if u else None,
            "update_ratio_vqf_min": min(u) if u else None,
            "update_ratio_vqf_max": max(u) if u else None,
        }
        if big_n:
            result["filters"][name]["run_1e6"] = _big_run(name, gyr, acc, mag, rate_hz, big_n,
                                                          params.get(name))
    if vqf_t:
        result["peers"]["vqf"] = {"batch_us_per_sample": statistics.median(vqf_t),
                                  "update_us": statistics.median(vqf_u)}
    return result


def _ratio(r: dict, key: str) -> str:
    if r.get(key) is None:
        return f"{'—':>7s} {'':12s}"
    return f"{r[key]:7.2f} {r[key + '_min']:5.2f}–{r[key + '_max']:<6.2f}"


def format_table(result: dict) -> str:
    vqf = result["peers"].get("vqf") or {}
    load = result.get("load")
    lines = [
        f"{result['samples']} samples at {result['rate_hz']:.1f} Hz, median of "
        f"{result['repeats']} interleaved repeats; update(): {result.get('update_calls')} "
        f"calls; {result.get('cpu', '?')}" + (f", load {load:.2f}" if load is not None else ""),
        f"{'filter':16s} {'batch µs/sample':>16s} {'÷ vqf':>7s} {'(min–max)':>12s} "
        f"{'update() µs':>12s} {'÷ vqf':>7s} {'(min–max)':>12s} {'run(1e6) s':>11s} "
        f"{'peak MB':>8s}",
    ]
    for name, fields in (result.get("params") or {}).items():
        lines.insert(1, f"{name}: not its defaults: " + ", ".join(
            f"{k} = {v}" for k, v in fields.items()))
    for name, r in result["filters"].items():
        big = r.get("run_1e6")
        tail = f" {big['seconds']:11.3f} {big['peak_mb']:8.1f}" if big else ""
        lines.append(f"{name:16s} {r['batch_us_per_sample']:16.3f} {_ratio(r, 'ratio_vqf')} "
                     f"{r['update_us']:12.2f} {_ratio(r, 'update_ratio_vqf')}{tail}")
    if vqf:
        lines.append(f"{'vqf':16s} {vqf['batch_us_per_sample']:16.3f} {1.0:7.2f} {'':12s} "
                     f"{vqf['update_us']:12.2f} {1.0:7.2f}")
        lines.append("  (vqf: C++ updateBatch; update() = its Python update() + getQuat9D())")
    else:
        lines.append("vqf not installed (pip install 'triax[peers]'): no ratio")
    return "\n".join(lines)


def default_names() -> list[str]:
    return list(VARIANTS)
