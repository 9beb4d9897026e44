"""Agreement between variants when nothing scores them (no reference: a user's own IMU).

Pure (no bus, no sockets, an injectable clock): :class:`Consensus` takes each unscored
variant's estimates (``input_seq``, ``input_t_device_ns``, ``quat_wxyz`` columns) and pairs
them **exactly by input_seq** — the IMU sample they estimate; never by nearest time. For every
input_seq held by at least two variants, and for each variant there, the *consensus of the
others* is the chordal mean of the other variants' quaternions (Markley's average, the
principal eigenvector of ``Σ q qᵀ``: :func:`triax.conventions.quat_average`, for
many samples at once); the variant's deviation from it is its Z-Y-X roll, pitch, yaw minus the
consensus's (wrapped into [−180°, 180°) by :func:`triax.conventions.wrap_deg`) and the total
angle of the rotation between the two. The **spread** of an input_seq is the RMS angle of all
its variants from their common chordal mean. What is shown is the RMS of these over the last
``window_s`` seconds of device time (and the total deviation over the run).

An input_seq waits for every variant heard in the last ``hold_s`` (the variants expected) and
is scored as soon as all of them have it (except in the ``max_wait_s`` after a new variant was
heard, when more may be on their way: then each waits ``max_wait_s``); one still incomplete
``max_wait_s`` after its first estimate arrived (or pushed out by ``max_pending`` newer ones) is
scored with the variants it has, the absent ones counted ``missing``. A late estimate of an
input_seq already scored is counted (``late``), never paired again; a second estimate of one
variant for one input_seq is counted (``duplicate``) and ignored. An input_seq only one variant
has is counted (``alone``).

Bounded: at most ``max_pending`` input_seqs wait, ``max_pending`` recently scored ones are
remembered (to recognise late estimates), the window is :class:`WindowSums` (the evaluator's:
the rows whose device time lies in ``(newest − window_s, newest]``, kept in the chunks they were
scored in, at most one chunk more than the window), at most ``max_variants`` variants (a new
one beyond them evicts the one silent longest). Quaternions from the bus whose norm is not
within [0.5, 1.5] (the codec already refused non-finite floats) are counted ``invalid`` and not
used; an input_seq scored whose device time is more than the window (at least 1 s) before the
newest scored (a restarted rig: input_seq and the device clock from 0 again) starts the window
afresh (``restarts``; input_seqs are scored in device time order within a pass, but one that
waited ``max_wait_s`` comes after newer complete ones: at a replay's full speed, more than a
window apart, that too starts the window afresh).
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict, deque
from collections.abc import Callable

import numpy as np

from triax.conventions import (
    quat_angle,
    quat_average,
    quat_conj,
    quat_multiply,
    quat_to_euler,
    wrap_deg,
)

from ..metrics import WindowSums

_DEG = 180.0 / math.pi
#: Complete input_seqs are scored together, this many at a time (or when the table is asked
#: for): one vectorised pass instead of one per batch.
SCORE_BATCH = 1024


def deviations(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For m input_seqs of k ≥ 2 variants each, ``q`` (m, k, 4) unit quaternions: each
    variant's deviation from the chordal mean of the *others* — ``euler`` (m, k, 3) roll,
    pitch, yaw differences in degrees (wrapped), ``total`` (m, k) the rotation angle in degrees
    — and ``spread`` (m,): the RMS angle of the k variants from their common chordal mean."""
    m, k, _ = q.shape
    euler = np.empty((m, k, 3))
    total = np.empty((m, k))
    e_all = quat_to_euler(q) * _DEG
    for i in range(k):
        others = np.delete(q, i, axis=1)
        mean = quat_average(others)
        euler[:, i] = wrap_deg(e_all[:, i] - quat_to_euler(mean) * _DEG)
        total[:, i] = quat_angle(quat_multiply(quat_conj(mean), q[:, i])) * _DEG
    mean_all = quat_average(q)[:, None, :]
    ang = quat_angle(quat_multiply(quat_conj(np.broadcast_to(mean_all, q.shape)), q)) * _DEG
    spread = np.sqrt(np.mean(ang ** 2, axis=1))
    return euler, total, spread


class _Variant:
    def __init__(self, window_s: float) -> None:
        self.window = WindowSums(window_s, 4)  # squared roll, pitch, yaw, total deviations
        self.n_run = 0
        self.sq_total_run = 0.0
        self.missing = 0
        self.alone = 0
        self.received = 0


class Consensus:
    """Unscored variants' estimates → each variant against the consensus of the others.
    Not thread-safe (the dashboard calls it under its lock)."""

    def __init__(self, window_s: float = 10.0, *, max_wait_s: float = 1.0, hold_s: float = 2.0,
                 max_pending: int = 4096, max_variants: int = 32,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.window_s = float(window_s)
        self.max_wait_s = max_wait_s
        self.hold_s = hold_s
        self.max_pending = max(1, int(max_pending))
        self.max_variants = max(2, int(max_variants))
        self.clock = clock
        # input_seq → [first arrival (clock), t_device_ns, {variant: quat}], oldest first
        self.pending: OrderedDict[int, list] = OrderedDict()
        self._done: deque[int] = deque()  # recently scored input_seqs, oldest first
        self._done_set: set[int] = set()
        self.variants: dict[str, _Variant] = {}
        self._heard: OrderedDict[str, float] = OrderedDict()  # oldest-silent first
        self._spread = WindowSums(self.window_s, 1)  # squared spreads
        self._settle_until = -math.inf  # before then, every input_seq waits max_wait_s
        self._settled = True
        self._ready: list[tuple[int, dict]] = []  # complete, not scored yet (SCORE_BATCH)
        self._t_newest: int | None = None  # device ns of the newest scored input_seq
        self.counts = {"scored": 0, "invalid": 0, "late": 0, "duplicate": 0, "restarts": 0,
                       "evicted": 0}

    # ---- input ----------------------------------------------------------------------------
    def forget(self, variant: str) -> None:
        """Drop a variant (it is scored now, or evicted by the dashboard)."""
        self.variants.pop(variant, None)
        self._heard.pop(variant, None)
        for entry in self.pending.values():
            entry[2].pop(variant, None)
        for _, quats in self._ready:
            quats.pop(variant, None)
        self._ready = [e for e in self._ready if len(e[1]) >= 2]

    def add(self, variant: str, input_seq, t_device_ns, quat_wxyz) -> None:
        """One batch of one variant's estimates (columns of equal length)."""
        now = self.clock()
        if variant not in self._heard and len(self._heard) >= self.max_variants:
            old = next(iter(self._heard))
            self.forget(old)
            self.counts["evicted"] += 1
        if variant not in self._heard or now - self._heard[variant] >= self.hold_s:
            self._settle_until = now + self.max_wait_s  # more variants may be on their way
        self._heard[variant] = now
        self._heard.move_to_end(variant)
        state = self.variants.get(variant)
        if state is None:
            state = self.variants[variant] = _Variant(self.window_s)
        seqs = np.asarray(input_seq, dtype=np.int64).reshape(-1)
        ts = np.asarray(t_device_ns, dtype=np.int64).reshape(-1)
        q = np.asarray(quat_wxyz, dtype=float).reshape(-1, 4)
        with np.errstate(over="ignore", invalid="ignore"):
            norm = np.linalg.norm(q, axis=1)
        ok = np.isfinite(norm) & (norm >= 0.5) & (norm <= 1.5)
        self.counts["invalid"] += int((~ok).sum())
        state.received += int(ok.sum())
        q = q[ok] / norm[ok, None]
        seqs, ts = seqs[ok], ts[ok]
        expected = self._expected(now)
        settled = now >= self._settle_until
        ready = []
        if settled and not self._settled:  # what waited while the variants were arriving
            ready = [s for s, e in self.pending.items()
                     if len(e[2]) >= 2 and expected.issubset(e[2])]
        self._settled = settled
        done, pending = self._done_set, self.pending
        n_expected = len(expected)
        late = duplicate = 0
        for s, t, qj in zip(seqs.tolist(), ts.tolist(), q, strict=True):
            if s in done:
                late += 1
                continue
            entry = pending.get(s)
            if entry is None:
                entry = pending[s] = [now, t, {}]
            quats = entry[2]
            if variant in quats:
                duplicate += 1
                continue
            quats[variant] = qj
            if settled and len(quats) >= max(2, n_expected) and expected.issubset(quats):
                ready.append(s)
        self.counts["late"] += late
        self.counts["duplicate"] += duplicate
        scored = [self._finish(s) for s in ready]
        self._ready += [x for x in scored if x is not None] + self._sweep(now)
        if len(self._ready) >= SCORE_BATCH:
            self._flush()

    def _flush(self) -> None:
        ready, self._ready = self._ready, []
        self._score(ready)

    def _expected(self, now: float) -> set[str]:
        return {v for v, t in self._heard.items() if now - t < self.hold_s}

    def _finish(self, s: int) -> tuple[int, dict] | None:
        """Take input_seq ``s`` out of the pending ones: its (t_device_ns, quats) to score, or
        None when fewer than two variants have it. The variants expected and absent (heard
        within ``hold_s`` before its first estimate arrived, or since) count it missing."""
        entry = self.pending.pop(s, None)
        if entry is None:
            return None
        expected = {v for v, h in self._heard.items() if h > entry[0] - self.hold_s}
        self._done.append(s)
        self._done_set.add(s)
        while len(self._done) > self.max_pending:
            self._done_set.discard(self._done.popleft())
        quats = entry[2]
        for v in expected.difference(quats):
            st = self.variants.get(v)
            if st is not None:
                st.missing += 1
        if len(quats) < 2:
            for v in quats:
                self.variants[v].alone += 1
            return None
        return entry[1], quats

    def _sweep(self, now: float) -> list[tuple[int, dict]]:
        """The input_seqs that waited long enough, or are too many, with what they have."""
        out = []
        while self.pending:
            s, entry = next(iter(self.pending.items()))
            if now - entry[0] < self.max_wait_s and len(self.pending) <= self.max_pending:
                break
            x = self._finish(s)
            if x is not None:
                out.append(x)
        return out

    def _score(self, entries: list[tuple[int, dict]]) -> None:
        """Score complete input_seqs, (t_device_ns, {variant: quat}) each, grouped by the set
        of variants present (one vectorised pass per group)."""
        if not entries:
            return
        entries = sorted(entries, key=lambda e: e[0])
        back_ns = int(max(1.0, self.window_s) * 1e9)
        start = 0
        for n, (t_ns, _) in enumerate(entries):
            if self._t_newest is not None and t_ns < self._t_newest - back_ns:
                self._restart()  # the device clock went back: a new run of the rig
                start = n  # (what came before is forgotten with it)
            if self._t_newest is None or t_ns > self._t_newest:
                self._t_newest = t_ns
        entries = entries[start:]
        groups: dict[tuple[str, ...], list[tuple[int, dict]]] = {}
        for e in entries:
            groups.setdefault(tuple(sorted(e[1])), []).append(e)
        for names, rows in groups.items():
            q = np.array([[quats[v] for v in names] for _, quats in rows])
            t = np.array([t_ns for t_ns, _ in rows], dtype=np.int64)
            euler, total, spread = deviations(q)
            for i, v in enumerate(names):
                st = self.variants[v]
                st.window.add(t, np.concatenate([euler[:, i] ** 2, total[:, i, None] ** 2],
                                                axis=1))
                st.n_run += len(rows)
                st.sq_total_run += float((total[:, i] ** 2).sum())
            self._spread.add(t, spread[:, None] ** 2)
            self.counts["scored"] += len(rows)
        self._prune()

    def _restart(self) -> None:
        self.counts["restarts"] += 1
        self._t_newest = None
        for st in self.variants.values():
            st.window.clear()
        self._spread.clear()
        self._done.clear()
        self._done_set.clear()

    def _prune(self) -> None:
        if self._t_newest is None:
            return
        for st in self.variants.values():
            st.window.prune(self._t_newest)
        self._spread.prune(self._t_newest)

    # ---- output ---------------------------------------------------------------------------
    def _sums(self, window: WindowSums) -> tuple[int, np.ndarray]:
        """A window's (rows, column sums) up to the newest scored time ((0, ()) before any)."""
        return (0, ()) if self._t_newest is None else window.sums(self._t_newest)

    def report(self) -> dict | None:
        """What the page shows (degrees; non-finite → None), or None while no variant is held."""
        self._ready += self._sweep(self.clock())
        self._flush()
        if not self.variants:
            return None
        out = {}
        worst, worst_x = None, -1.0
        for v, st in self.variants.items():
            n, s = self._sums(st.window)
            rms = [math.sqrt(x / n) for x in s] if n else [None] * 4
            out[v] = {"roll_deg": _r(rms[0]), "pitch_deg": _r(rms[1]), "yaw_deg": _r(rms[2]),
                      "total_deg": _r(rms[3]), "n_window": n, "n_run": st.n_run,
                      "run_total_deg": _r(math.sqrt(st.sq_total_run / st.n_run)
                                          if st.n_run else None),
                      "missing": st.missing, "alone": st.alone}
            if n and rms[3] is not None and rms[3] > worst_x:
                worst, worst_x = v, rms[3]
        n_sp, sp = self._sums(self._spread)
        return {"window_s": self.window_s, "variants": out,
                "spread_deg": _r(math.sqrt(sp[0] / n_sp) if n_sp else None),
                "n_window": n_sp, "worst": worst, "pending": len(self.pending),
                "counts": dict(self.counts)}


def _r(x: float | None, nd: int = 3) -> float | None:
    return round(x, nd) if x is not None and math.isfinite(x) else None
