"""The live evaluator: every attitude variant on the bus scored against the reference.

:class:`EvaluatorCore` is pure (messages in, :class:`EvaluationStats` out; no bus).
:class:`EvaluatorService` is the loop around it: Zenoh callbacks put messages into an unbounded
FIFO, the service thread feeds them to the core in arrival order, publishes each variant's
statistics at ``publish_hz`` on ``triax/<rig>/eval/<variant>`` and its health (:mod:`triax.health`)
on ``triax/<rig>/health/evaluator`` about once a second. It scores messages of one source per key
only (:mod:`triax.sources`): another run's estimates or references are refused and counted in
``foreign``, never scored.

**Join.** An estimate is paired with the reference sample of the same join key — never by
arrival time:

- ``join="seq"`` (default): the estimate's ``input_seq`` with the reference's ``seq``. The
  ingest service gives a ReferenceAttitude the ``seq`` and ``t_device_ns`` of the encoder sample
  it comes from, and the rig (and the simulator) sends one encoder frame per IMU frame with the
  same SEQ and device time, so the IMU and reference streams match 1:1 on ``seq``. A pair whose
  device times differ is still scored but counted in ``join_time_mismatch`` (health).
- ``join="t_device"``: the estimate's ``input_t_device_ns`` with the reference's
  ``t_device_ns`` (exact, both from the board's clock) — for sources whose IMU and reference
  sequence numbers are not 1:1.

Either side may arrive first; the other waits in a table. **Expiry** (bounded memory): the
evaluator's clock is the newest device time seen on any stream; a waiting estimate older than
``max_lag_s`` behind it is dropped and counted in its variant's ``n_missing``, a reference older
than that is retired: every reference is, used or not, so ``refs_retired`` grows with the
reference stream on a healthy run (no alarm); ``refs_unused`` counts the retired ones no
variant used.

**Scoring** — the offline evaluator's metrics, unchanged: both quaternions (body→NED on the bus)
are taken to ENU with :func:`triax.conventions.ned_to_enu` (what ``frame="ENU"`` filters give
offline) and scored with :func:`.metrics.sample_errors` into :class:`.metrics.RunningRmse`: BROAD's
total / heading / inclination and the wrapped Z-Y-X roll / pitch / yaw errors. Every matched
pair whose quaternions are finite is scored (the live stream has no "movement" mask). The run
statistics cover every scored pair; the window covers the scored pairs whose reference device
time lies in ``(t_newest − window_s, t_newest]``, ``t_newest`` the newest scored device time of
that variant.

**Declination** (``declination_deg``): the filters' heading is magnetic; the reference's is
true north (the turntable's). The site's declination is added to every estimate's heading
(``q_z(δ) ⊗ q_est`` in NED) before the join, and reported in every EvaluationStats.

**Alignment** (``align=True``): per variant, the first ``align_window_s`` seconds (device time)
of matched pairs are collected *without scoring*; when the window is complete, the constant
rotations are estimated with :func:`.align.align` (the routine of the offline ``--align``, in
ENU as offline), then applied to the collected pairs — which are scored then — and to every later
pair. Until then the variant publishes no statistics (its run would be empty). The reported
``q_align_earth_wxyz`` is ``q_E`` expressed in NED (the bus's earth frame), ``q_align_body_wxyz``
is ``q_S`` (body side; frame-independent): ``q_ref ≈ q_E ⊗ q_est ⊗ q_S``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from triax.schemas import (
    AngleRms,
    AttitudeError,
    AttitudeEstimate,
    EvaluationStats,
    ReferenceAttitude,
    StreamEnd,
    codec,
    keys,
)
from triax.schemas.base import MAX_BATCH
from triax.schemas.codec import Columns

from triax.conventions import (
    Q_ENU_FROM_NED,
    enu_to_ned,
    quat_canonical,
    quat_from_axis_angle,
    quat_multiply,
    quat_to_euler,
)
from triax.flow import Service
from triax.health import SAMPLES, HealthFields
from triax.sources import Source

from .align import Alignment
from .align import align as estimate_alignment
from .metrics import ERROR_KEYS, RunningRmse, WindowSums, WrapRule, finite_quat, sample_errors

log = logging.getLogger("triax.evaluator")
SERVICE = "evaluator"
JOINS = ("seq", "t_device")
#: the error stream goes out at most this often (viewers draw at 25–60 Hz)
ERROR_PERIOD_S = 0.02
_MAX_SHOWN = 4096  # error-stream pairs kept per variant until taken (a core without service)


def _thin(chunk: tuple, stride: int) -> tuple:
    """The pairs of a chunk ``(t, q_est, q_ref, seq)`` whose seq is a multiple of ``stride``."""
    if stride == 1:
        return chunk
    keep = chunk[3] % stride == 0
    return chunk if keep.all() else tuple(c[keep] for c in chunk)


def _enu(q_ned: np.ndarray) -> np.ndarray:
    return quat_multiply(Q_ENU_FROM_NED, q_ned)


def earth_rotation_enu_to_ned(q_e_enu: np.ndarray) -> np.ndarray:
    """An earth-side rotation estimated in ENU, expressed in NED: ``Q⁻¹ ⊗ q_E ⊗ Q``."""
    return quat_canonical(quat_multiply(quat_multiply(Q_ENU_FROM_NED, q_e_enu), Q_ENU_FROM_NED))


def angle_rms(result: dict) -> AngleRms:
    """A :meth:`RunningRmse.result` dict → :class:`AngleRms`."""
    return AngleRms(roll_deg=result["roll_rmse_deg"], pitch_deg=result["pitch_rmse_deg"],
                    yaw_deg=result["yaw_rmse_deg"], total_deg=result["total_rmse_deg"],
                    heading_deg=result["heading_rmse_deg"],
                    inclination_deg=result["inclination_rmse_deg"])


@dataclass(frozen=True)
class EvaluatorConfig:
    rig: str = "rig1"
    window_s: float = 10.0
    publish_hz: float = 4.0
    align: bool = False
    align_window_s: float = 10.0
    max_lag_s: float = 2.0
    join: str = "seq"
    wrap_rule: WrapRule = "wrap"
    #: the site's magnetic declination (east positive): added to every estimate's heading
    #: (magnetic north → the reference's true north) before scoring
    declination_deg: float = 0.0
    variants: tuple[str, ...] | None = None  #: None: every variant on the bus
    health_period_s: float = 1.0
    hold_s: float = 30.0  #: references wait this long for a variant that falls behind
    max_pending: int = 200_000  #: hard cap per table, whatever the clocks say
    max_variants: int = 64  #: variants scored at most; estimates of more count as ignored
    queue_samples: int = 16384  #: samples queued at most (then the bus waits)
    #: the per-sample error stream (triax/<rig>/error/<variant>) thinned to about this many
    #: pairs a second (the same seqs for every variant); 0: not published
    error_hz: float = 50.0


@dataclass
class _Variant:
    name: str
    run: RunningRmse = field(default_factory=RunningRmse)
    pending: dict = field(default_factory=dict)  # key -> (t_device_ns, q_est_enu, finite)
    #: chunks of matched pairs not yet scored: (t_ns (k,), q_est_enu (k, 4), q_ref_enu (k, 4),
    #: seq (k,))
    matched: list = field(default_factory=list)
    n_unscored: int = 0
    shown: list = field(default_factory=list)  # chunks of the error stream's, not yet taken
    n_shown: int = 0
    window: WindowSums | None = None  # squared errors (ERROR_KEYS order) of the window
    t_newest: int | None = None
    t_input_ns: int | None = None  # newest input device time of its estimates
    n_missing: int = 0
    n_matched: int = 0
    received: int = 0
    params_hash: str = ""
    alignment: Alignment | None = None
    align_buf: list = field(default_factory=list)
    align_t0: int | None = None
    align_t1: int | None = None
    stats_seq: int = 0


class EvaluatorCore:
    """Joins estimates with the reference and keeps per-variant RMS (run and window)."""

    def __init__(self, config: EvaluatorConfig | None = None,
                 source: Source | None = None) -> None:
        self.cfg = config or EvaluatorConfig()
        self._source = (source or Source()).fields  # stamped on every EvaluationStats
        if self.cfg.join not in JOINS:
            raise ValueError(f"join must be one of {JOINS}, got {self.cfg.join!r}")
        if not self.cfg.window_s > 0:
            raise ValueError("window_s must be positive")
        self.variants: dict[str, _Variant] = {}
        # magnetic → true north: a rotation about NED's down axis, applied on the earth side
        self._q_decl = quat_from_axis_angle(np.array([0.0, 0.0, 1.0]),
                                            np.radians(self.cfg.declination_deg)) \
            if self.cfg.declination_deg else None
        self.refs: dict[int, list] = {}  # key -> [t_device_ns, q_ref_enu, uses, finite]
        self.now_ns: int | None = None  # newest device time seen on any stream
        self.ref_now_ns: int | None = None  # newest device time of the reference stream
        self._last_expiry: int | None = None
        self.counters = {"references": 0, "estimates": 0, "matched": 0, "refs_unused": 0,
                         "refs_retired": 0, "estimates_expired": 0, "join_time_mismatch": 0,
                         "duplicate_references": 0, "ignored_variants": 0,
                         "nonfinite_pairs": 0, "alignments": 0, "errors_out": 0}
        self._stride: int | None = None  # the error stream's thinning, once the rate is known
        self._first_ref: tuple[int, int] | None = None  # (seq, t_device_ns)
        self._error_seq: dict[str, int] = {}

    # ---- input ------------------------------------------------------------------------------
    def _variant(self, name: str) -> _Variant:
        v = self.variants.get(name)
        if v is None:
            v = self.variants[name] = _Variant(name, window=WindowSums(self.cfg.window_s,
                                                                       len(ERROR_KEYS)))
        return v

    def _tick(self, t_ns: int) -> None:
        if self.now_ns is None or t_ns > self.now_ns:
            self.now_ns = t_ns
        lag = int(self.cfg.max_lag_s * 1e9)
        if self._last_expiry is None:
            self._last_expiry = self.now_ns
        elif self.now_ns - self._last_expiry >= lag // 4:
            self.expire()

    def add_reference(self, msg: ReferenceAttitude) -> None:
        self.add_reference_batch(codec.from_messages([msg]))

    def add_reference_batch(self, batch) -> None:
        """A batch of references (:class:`~triax.schemas.codec.Columns`, or a pydantic
        ReferenceBatch)."""
        n = len(batch)
        self.counters["references"] += n
        q_ref = _enu(np.asarray(batch.quat_wxyz, dtype=float).reshape(n, 4))
        ok = finite_quat(q_ref).tolist()
        seqs = np.asarray(batch.seq).tolist()
        t = np.asarray(batch.t_device_ns).tolist()
        join = seqs if self.cfg.join == "seq" else t
        self._learn_rate(seqs[-1], t[-1])
        refs = self.refs
        waiting = [v for v in self.variants.values() if v.pending]  # usually none: the
        before = len(refs)  # reference comes first
        entries = [[t[i], q_ref[i], 0, ok[i], seqs[i]] for i in range(n)]
        refs.update(zip(join, entries, strict=True))
        if len(refs) - before < n:  # some were there already
            self.counters["duplicate_references"] += n - (len(refs) - before)
        for v in waiting:
            pending = v.pending
            for key, entry in zip(join, entries, strict=True):
                est = pending.pop(key, None)
                if est is not None:
                    self._match(v, est[0], est[1], est[2], entry)
        t_max = max(t)
        if self.ref_now_ns is None or t_max > self.ref_now_ns:
            self.ref_now_ns = t_max
        self._tick(t_max)
        if len(refs) > self.cfg.max_pending:
            self._drop_oldest_refs()

    def _learn_rate(self, seq: int, t_ns: int) -> None:
        """The reference stream's rate, from its first sample and a later one: the error
        stream's stride (``round(rate / error_hz)``)."""
        if self._stride is not None or self.cfg.error_hz <= 0:
            return
        if self._first_ref is None:
            self._first_ref = (seq, t_ns)
            return
        s0, t0 = self._first_ref
        if seq - s0 >= 2 and t_ns > t0:
            rate_hz = (seq - s0) / ((t_ns - t0) * 1e-9)
            self._stride = max(1, round(rate_hz / self.cfg.error_hz))

    def add_estimate(self, msg: AttitudeEstimate) -> None:
        self.add_estimate_batch(codec.from_messages([msg]))

    def add_estimate_batch(self, batch) -> None:
        """A batch of one variant's estimates (columns, or a pydantic AttitudeBatch)."""
        n = len(batch)
        self.counters["estimates"] += n
        name = batch.variant
        if (self.cfg.variants is not None and name not in self.cfg.variants) or (
                name not in self.variants and len(self.variants) >= self.cfg.max_variants):
            self.counters["ignored_variants"] += n
            return
        v = self._variant(name)
        v.received += n
        v.params_hash = batch.params_hash
        q_ned = np.asarray(batch.quat_wxyz, dtype=float).reshape(n, 4)
        if self._q_decl is not None:
            q_ned = quat_multiply(self._q_decl, q_ned)
        q_est = _enu(q_ned)
        ok = finite_quat(q_est).tolist()
        t = np.asarray(batch.input_t_device_ns).tolist()
        join = np.asarray(batch.input_seq).tolist() if self.cfg.join == "seq" else t
        refs = self.refs
        pending = v.pending
        entries = [refs.get(k) for k in join]
        hits = [i for i, e in enumerate(entries) if e is not None]
        if hits and self.cfg.align and v.alignment is None:  # aligning: pair by pair
            for i in hits:
                self._match(v, t[i], q_est[i], ok[i], entries[i])
        elif hits:
            self._match_many(v, [entries[i] for i in hits], np.asarray(t)[hits], q_est[hits],
                             np.asarray(ok)[hits])
        if len(hits) < n:  # their references have not come yet: they wait
            for i, entry in enumerate(entries):
                if entry is not None:
                    continue
                pending[join[i]] = (t[i], q_est[i], ok[i])
                if len(pending) > self.cfg.max_pending:
                    del pending[next(iter(pending))]  # the oldest waiting
                    v.n_missing += 1
                    self.counters["estimates_expired"] += 1
        t_max = max(t)
        if v.t_input_ns is None or t_max > v.t_input_ns:
            v.t_input_ns = t_max
        self._tick(t_max)

    def _drop_oldest_refs(self) -> None:
        """Over the hard cap: the oldest references go (O(1) each: the table keeps arrival
        order)."""
        refs = self.refs
        while len(refs) > self.cfg.max_pending:
            entry = refs.pop(next(iter(refs)))
            self.counters["refs_retired"] += 1
            if entry[2] == 0:
                self.counters["refs_unused"] += 1

    def _match(self, v: _Variant, t_est_ns: int, q_est_enu: np.ndarray, est_ok: bool,
               ref: list) -> None:
        t_ref, q_ref, _, ref_ok, seq = ref
        ref[2] += 1
        if t_est_ns != t_ref:
            self.counters["join_time_mismatch"] += 1
        if not (est_ok and ref_ok):
            self.counters["nonfinite_pairs"] += 1
            return
        self.counters["matched"] += 1
        v.n_matched += 1
        if self.cfg.align and v.alignment is None:
            v.align_buf.append((t_ref, q_est_enu, q_ref, seq))
            v.align_t0 = t_ref if v.align_t0 is None else min(v.align_t0, t_ref)
            v.align_t1 = t_ref if v.align_t1 is None else max(v.align_t1, t_ref)
            if v.align_t1 - v.align_t0 >= self.cfg.align_window_s * 1e9 and len(v.align_buf) >= 3:
                self._finish_alignment(v)
            return
        self._keep(v, (np.array([t_ref], dtype=np.int64), q_est_enu[None, :], q_ref[None, :],
                       np.array([seq], dtype=np.int64)))

    def _match_many(self, v: _Variant, refs: list, t_est: np.ndarray, q_est: np.ndarray,
                    est_ok: np.ndarray) -> None:
        """:meth:`_match` of many pairs at once (not while aligning): the references'
        entries, and the estimates' device times, quaternions (ENU) and finiteness."""
        for r in refs:
            r[2] += 1
        t_ref = np.array([r[0] for r in refs], dtype=np.int64)
        self.counters["join_time_mismatch"] += int(np.count_nonzero(t_ref != t_est))
        good = est_ok & np.array([r[3] for r in refs], dtype=bool)
        k = int(np.count_nonzero(good))
        self.counters["nonfinite_pairs"] += len(refs) - k
        if not k:
            return
        self.counters["matched"] += k
        v.n_matched += k
        q_ref = np.array([r[1] for r in refs])
        seq = np.array([r[4] for r in refs], dtype=np.int64)
        chunk = (t_ref, q_est, q_ref, seq)
        if k < len(refs):
            chunk = tuple(c[good] for c in chunk)
        self._keep(v, chunk)

    def _keep(self, v: _Variant, chunk: tuple) -> None:
        """Matched pairs (a chunk of arrays) for scoring, and those of the error stream."""
        v.matched.append(chunk)
        v.n_unscored += len(chunk[0])
        if self.cfg.error_hz > 0 and v.n_shown < _MAX_SHOWN:
            shown = chunk[3] % (self._stride or 1) == 0
            if shown.all():
                v.shown.append(chunk)
                v.n_shown += len(chunk[0])
            elif shown.any():
                v.shown.append(tuple(c[shown] for c in chunk))
                v.n_shown += int(np.count_nonzero(shown))
        if v.n_unscored >= 512:
            self._score(v)

    def take_errors(self, final: bool = False) -> dict[str, list[Columns]]:
        """The error stream since the last call, per variant (batches of at most MAX_BATCH):
        the matched pairs whose seq is a multiple of the stride, scored as :meth:`_score`
        scores them (the same function on the same pairs), every variant's in one go. Until
        the reference's rate (the stride) is known nothing is taken (the pairs wait, bounded),
        unless ``final``: so what is shown does not depend on when the call came."""
        if self._stride is None and self.cfg.error_hz > 0 and not final:
            return {}
        stride = self._stride or 1
        shown = [(v, v.shown) for v in self.variants.values() if v.shown]
        for v, _ in shown:
            v.shown = []
            v.n_shown = 0
        # pairs kept before the reference's rate (the stride) was known are thinned now, so
        # what is shown does not depend on which stream's batches came first
        shown = [(v, cs) for v, cs in ((v, [_thin(c, stride) for c in cs]) for v, cs in shown)
                 if any(len(c[0]) for c in cs)]
        if not shown:
            return {}
        chunks = [c for _, cs in shown for c in cs]
        t = np.concatenate([c[0] for c in chunks])
        q_est = np.concatenate([c[1] for c in chunks])
        q_ref = np.concatenate([c[2] for c in chunks])
        seqs = np.concatenate([c[3] for c in chunks])
        sizes = [sum(len(c[0]) for c in cs) for _, cs in shown]
        start = 0
        for (v, _), m in zip(shown, sizes, strict=True):
            if v.alignment is not None:
                q_est[start:start + m] = v.alignment.apply(q_est[start:start + m])
            start += m
        errs = sample_errors(q_est, q_ref, self.cfg.wrap_rule)
        deg = {k: np.degrees(np.asarray(errs[k], dtype=float)) for k in ERROR_KEYS}
        q_e = quat_canonical(enu_to_ned(q_est))
        q_r = quat_canonical(enu_to_ned(q_ref))
        e_e, e_r = np.degrees(quat_to_euler(q_e)), np.degrees(quat_to_euler(q_r))
        error = np.stack([deg["roll"], deg["pitch"], deg["yaw"]], axis=1)
        now = time.time_ns()
        out: dict[str, list[Columns]] = {}
        start = 0
        for (v, _), m in zip(shown, sizes, strict=True):
            sl = slice(start, start + m)
            start += m
            first = self._error_seq.get(v.name, 0)
            self._error_seq[v.name] = first + m
            cols = codec.columns(
                AttitudeError, self.cfg.rig, self._source["run_id"],
                self._source["session_id"], variant=v.name, seq=np.arange(first, first + m),
                t_device_ns=t[sl], t_host_ns=np.full(m, now), input_seq=seqs[sl],
                quat_wxyz=q_e[sl], ref_quat_wxyz=q_r[sl], euler_deg=e_e[sl],
                ref_euler_deg=e_r[sl], error_deg=error[sl],
                total_deg=np.clip(deg["total"][sl], 0.0, 180.0),
                heading_deg=np.clip(deg["heading"][sl], -180.0, 180.0),
                inclination_deg=np.clip(deg["inclination"][sl], 0.0, 180.0))
            self.counters["errors_out"] += m
            out[v.name] = _split(cols)
        return out

    def _finish_alignment(self, v: _Variant) -> None:
        q_est = np.array([m[1] for m in v.align_buf])
        q_ref = np.array([m[2] for m in v.align_buf])
        v.alignment = estimate_alignment(q_est, q_ref)
        self.counters["alignments"] += 1
        log.info("%s: aligned on %d samples: %s", v.name, len(v.align_buf),
                 v.alignment.as_dict())
        buf = v.align_buf
        v.align_buf = []
        self._keep(v, (np.array([m[0] for m in buf], dtype=np.int64),
                       np.array([m[1] for m in buf]), np.array([m[2] for m in buf]),
                       np.array([m[3] for m in buf], dtype=np.int64)))
        self._score(v)

    # ---- scoring ----------------------------------------------------------------------------
    def _score(self, v: _Variant) -> None:
        if not v.matched:
            return
        chunks = v.matched
        v.matched = []
        v.n_unscored = 0
        t = np.concatenate([c[0] for c in chunks])
        q_est = np.concatenate([c[1] for c in chunks])
        q_ref = np.concatenate([c[2] for c in chunks])
        if v.alignment is not None:
            q_est = v.alignment.apply(q_est)
        errs = sample_errors(q_est, q_ref, self.cfg.wrap_rule)
        v.run.update(errs)
        sq = np.stack([np.asarray(errs[k], dtype=float) ** 2 for k in ERROR_KEYS], axis=1)
        v.window.add(t, sq)
        t_max = int(t.max())
        v.t_newest = t_max if v.t_newest is None else max(v.t_newest, t_max)
        v.window.prune(v.t_newest)

    def flush(self) -> None:
        """Score every matched pair not yet scored (stats call this)."""
        for v in self.variants.values():
            self._score(v)

    def expire(self) -> None:
        """Drop what can no longer be paired (O(1) per entry: the tables keep arrival order,
        which follows device time; an entry out of order waits behind an older one).

        A reference goes once every variant still estimating has passed it by ``max_lag_s``
        (a variant more than ``hold_s`` behind the newest device time counts as stopped; with
        no variant yet, references wait ``hold_s``): a variant that falls behind finds its
        references still there. An estimate goes once the reference stream has passed it by
        ``max_lag_s``: its reference is not coming (``n_missing``).
        """
        if self.now_ns is None:
            return
        self._last_expiry = self.now_ns
        lag = int(self.cfg.max_lag_s * 1e9)
        hold = int(max(self.cfg.hold_s, self.cfg.max_lag_s) * 1e9)
        active = [v.t_input_ns for v in self.variants.values()
                  if v.t_input_ns is not None and self.now_ns - v.t_input_ns <= hold]
        ref_cut = (min(active) if active else self.now_ns - hold + lag) - lag
        refs = self.refs
        while refs:
            key = next(iter(refs))
            if refs[key][0] >= ref_cut:
                break
            entry = refs.pop(key)
            self.counters["refs_retired"] += 1
            if entry[2] == 0:
                self.counters["refs_unused"] += 1
        est_cut = (self.ref_now_ns if self.ref_now_ns is not None else self.now_ns) - lag
        for v in self.variants.values():
            pending = v.pending
            while pending:
                key = next(iter(pending))
                if pending[key][0] >= est_cut:
                    break
                del pending[key]
                v.n_missing += 1
                self.counters["estimates_expired"] += 1

    # ---- output -----------------------------------------------------------------------------
    def window_result(self, v: _Variant) -> dict:
        acc = RunningRmse()
        if v.t_newest is None:
            return acc.result()
        acc.samples, sums = v.window.sums(v.t_newest)
        acc.sumsq = {k: float(sums[i]) for i, k in enumerate(ERROR_KEYS)}
        return acc.result()

    def stats(self, variant: str, t_host_ns: int | None = None) -> EvaluationStats | None:
        """The variant's statistics now, or None while nothing of it has been scored."""
        v = self.variants.get(variant)
        if v is None:
            return None
        self._score(v)
        run = v.run.result()
        if run["samples"] == 0:
            return None
        win = self.window_result(v)
        q_e = q_s = None
        if v.alignment is not None:
            q_e = tuple(float(x) for x in earth_rotation_enu_to_ned(v.alignment.q_E))
            q_s = tuple(float(x) for x in v.alignment.q_S)
        msg = EvaluationStats(
            rig=self.cfg.rig, seq=v.stats_seq, t_device_ns=int(v.t_newest),
            t_host_ns=time.time_ns() if t_host_ns is None else t_host_ns, **self._source,
            variant=variant,
            run=angle_rms(run), window=angle_rms(win) if win["samples"] else None,
            window_s=self.cfg.window_s, n_run=run["samples"], n_window=win["samples"],
            n_missing=v.n_missing, declination_deg=self.cfg.declination_deg,
            q_align_earth_wxyz=q_e, q_align_body_wxyz=q_s)
        v.stats_seq += 1
        return msg

    def all_stats(self) -> list[EvaluationStats]:
        out = []
        for name in list(self.variants):
            s = self.stats(name)
            if s is not None:
                out.append(s)
        return out

    def pending_counts(self) -> dict[str, int]:
        return {"pending_references": len(self.refs),
                "pending_estimates": sum(len(v.pending) for v in self.variants.values()),
                "aligning_samples": sum(len(v.align_buf) for v in self.variants.values())}


def _split(cols: Columns) -> list[Columns]:
    n = len(cols)
    if n <= MAX_BATCH:
        return [cols]
    return [cols.take(slice(i, i + MAX_BATCH)) for i in range(0, n, MAX_BATCH)]


class EvaluatorService(Service):
    """The loop (:class:`triax.flow.Service`). ``bus`` is a :class:`triax.bus.Bus`."""

    name = SERVICE
    batch_samples = 4 * MAX_BATCH

    def __init__(self, config: EvaluatorConfig, bus) -> None:
        if not config.publish_hz > 0:
            raise ValueError("publish_hz must be positive")
        super().__init__(bus, config.rig, queue_samples=config.queue_samples,
                         health_period_s=config.health_period_s, logger=log)
        self.cfg = config
        self.core = EvaluatorCore(config, source=bus.source)
        self.stats_pubs: dict[str, object] = {}
        self.error_pubs: dict[str, object] = {}
        self.received = {"reference": 0, "attitude": 0}
        self.published = 0
        self.published_errors = 0
        self._rates_now = dict(self.received)  # at the last report: for the waiting state
        self._last_stats = time.monotonic()
        self._last_errors = 0.0

    def setup(self) -> None:
        rig = self.cfg.rig
        self.subscribe(ReferenceAttitude, keys.reference(rig))
        self.subscribe(AttitudeEstimate, keys.attitude(rig, "*"))

    def fields(self) -> HealthFields:
        counters = {**self.core.counters, **self.core.pending_counts(),
                    "received": sum(self.received.values()), "published": self.published,
                    "received_reference": self.received["reference"],
                    "received_attitude": self.received["attitude"],
                    "published_eval": self.published,
                    "published_error": self.published_errors,
                    "variants": len(self.core.variants)}
        for name, v in self.core.variants.items():
            counters[f"n_missing_{name}"] = v.n_missing
        state = self.state
        if state == "running" and self.received == self._rates_now:
            state = "waiting"  # nothing arrived since the last report
        self._rates_now = dict(self.received)
        return HealthFields(state, counters, {SAMPLES: self.received["attitude"],
                                              **self.received, "eval": self.published})

    def _publisher(self, table: dict, schema, key: str):
        pub = table.get(key)
        if pub is None:
            pub = table[key] = self.bus.publisher(schema, key)
        return pub

    def publish_stats(self) -> None:
        self._last_stats = time.monotonic()
        for s in self.core.all_stats():
            pub = self._publisher(self.stats_pubs, EvaluationStats,
                                  keys.evaluation(self.cfg.rig, s.variant))
            try:
                pub.put(s)
                self.published += 1
            except Exception as exc:  # noqa: BLE001
                self.health.error(f"publish {s.variant} failed: {exc!r}", "publish")

    def publish_error_stream(self, final: bool = False) -> None:
        """The error stream: the pairs matched since the last time, thinned."""
        for variant, batches in self.core.take_errors(final).items():
            pub = self._publisher(self.error_pubs, AttitudeError,
                                  keys.error(self.cfg.rig, variant))
            for cols in batches:
                try:
                    pub.put(cols)
                    self.published_errors += len(cols)
                except Exception as exc:  # noqa: BLE001
                    self.publish_errors += 1
                    self.health.error(f"publish {variant} errors failed: {exc!r}", "publish")

    def handle(self, msg) -> None:
        """One queued item: a reference or estimate (columns or a message), or a stream
        end."""
        if isinstance(msg, tuple) and len(msg) == 3:
            self.on_end(*msg)
            return
        self.process([(0, msg)])

    def process(self, items: list) -> None:
        for _, msg in items:
            try:
                if isinstance(msg, ReferenceAttitude):
                    self.received["reference"] += 1
                    self.core.add_reference(msg)
                elif isinstance(msg, AttitudeEstimate):
                    self.received["attitude"] += 1
                    self.core.add_estimate(msg)
                elif msg.sample is ReferenceAttitude:
                    self.received["reference"] += len(msg)
                    self.core.add_reference_batch(msg)
                else:
                    self.received["attitude"] += len(msg)
                    self.core.add_estimate_batch(msg)
            except Exception as exc:  # noqa: BLE001 — one message never stops the evaluator
                self.process_errors += 1
                what = type(msg).__name__
                self.health.error(f"{what}: {exc!r}", f"process:{type(exc).__name__}")

    def on_end(self, key: str, end: StreamEnd, taken: int) -> None:
        self.acks.done(key, end, taken)
        self._guarded(self.publish_error_stream)
        self._guarded(self.publish_stats)  # the scores with everything of that stream
        self.health.report(reliable=True)

    def periodic(self) -> None:
        now = time.monotonic()
        if now - self._last_errors >= ERROR_PERIOD_S:
            self._last_errors = now
            self._guarded(self.publish_error_stream)
        if time.monotonic() - self._last_stats >= 1.0 / self.cfg.publish_hz:
            self._guarded(self.core.expire)
            self._guarded(self.publish_stats)

    def finish(self) -> None:
        self._guarded(self.publish_error_stream, True)
        self._guarded(self.publish_stats)


__all__ = ["JOINS", "SERVICE", "EvaluatorConfig", "EvaluatorCore", "EvaluatorService",
           "angle_rms", "earth_rotation_enu_to_ned"]
