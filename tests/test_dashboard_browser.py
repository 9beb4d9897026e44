"""The dashboard page in a real headless Chromium (Debian's /usr/bin/chromium via Playwright),
fed over a real loopback Zenoh session with synthetic, moving data: a rotating reference, three
variants with their own errors, evaluation statistics that change, and service health.

``TRIAX_DASHBOARD_SCREENSHOT=docs/dashboard.png`` also saves a screenshot of the page.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from support import free_port, wait_for
from triax.schemas import (
    AngleRms,
    AttitudeError,
    AttitudeEstimate,
    EvaluationStats,
    FilterStateSample,
    MagCalibrationState,
    ServiceHealth,
    codec,
    keys,
)
from triax.services.evaluate.dashboard.server import DashboardConfig, DashboardService

from triax.bus import BusSettings, open_bus
from triax.conventions import euler_to_quat, quat_angle, quat_conj, quat_multiply, wrap_deg

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update",
                  "--disable-sync"]
try:
    from playwright.sync_api import sync_playwright
except ImportError:  # pragma: no cover — CI installs it with the test extra
    sync_playwright = None

pytestmark = [
    pytest.mark.skipif(sync_playwright is None,
                       reason="playwright is not installed (pip install -e '.[test]')"),
    pytest.mark.skipif(not (os.path.exists(CHROMIUM) or shutil.which("chromium")),
                       reason=f"{CHROMIUM} is missing (apt-get install -y chromium)"),
]

RIG = "dashtest"
VARIANTS = {  # name: (bias deg [roll, pitch, yaw], noise deg, drift deg/s on yaw)
    "ekf_dcm_ext": ((0.4, -0.3, 1.0), 0.5, 0.02),
    "madgwick": ((1.0, 0.6, -2.0), 0.9, -0.05),
    "gauss_newton": ((-2.0, 1.5, 4.0), 1.5, 0.1),
}
#: what the Kalman variants' filter states claim (tilt σ, heading σ in degrees, phase);
#: madgwick has no covariance, so no FilterState, and gauss_newton's is not running yet
CLAIMS = {"ekf_dcm_ext": (0.9, 2.5, "running"), "gauss_newton": (3.0, 7.0, "calibrating")}


def reference_euler_deg(t: float) -> np.ndarray:
    """A moving turntable: roll and pitch swing, yaw turns at 40 °/s (and wraps)."""
    return np.array([35.0 * math.sin(2 * math.pi * 0.11 * t),
                     20.0 * math.sin(2 * math.pi * 0.07 * t + 1.0),
                     ((40.0 * t + 180.0) % 360.0) - 180.0])


class SyntheticRig:
    """Publishes the evaluator's error stream (reference + estimates) and, as the estimators
    do, the estimates on ``attitude/*`` at ``rate_hz``, stats at 2 Hz and health at 1 Hz."""

    def __init__(self, bus, rate_hz: float = 200.0) -> None:
        self.rate_hz = rate_hz
        self.rng = np.random.default_rng(7)
        self.err_pubs = {v: bus.publisher(AttitudeError, keys.error(RIG, v))
                         for v in VARIANTS}
        self.est_pubs = {v: bus.publisher(AttitudeEstimate, keys.attitude(RIG, v))
                         for v in VARIANTS}
        self.stats_pubs = {v: bus.publisher(EvaluationStats, keys.evaluation(RIG, v))
                           for v in VARIANTS}
        self.state_pubs = {v: bus.publisher(FilterStateSample, keys.filter_state(RIG, v),
                                            data=False) for v in CLAIMS}
        self.health_pubs = {s: bus.publisher(ServiceHealth, keys.health(RIG, s), data=False)
                            for s in ("ingest", "estimate", "evaluator")}
        self.sq_run = {v: np.zeros(3) for v in VARIANTS}
        self.window = {v: [] for v in VARIANTS}
        self.n = 0
        self.latest_q: dict[str, np.ndarray] = {}
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.t0 = time.monotonic()

    def start(self) -> None:
        self.t0 = time.monotonic()
        self.thread.start()

    def stop(self) -> None:
        self.stop_event.set()
        self.thread.join(timeout=5)

    def _sample(self, t: float) -> None:
        seq = self.n
        t_dev = int(t * 1e9)
        common = dict(rig=RIG, seq=seq, t_device_ns=t_dev, t_host_ns=time.time_ns())
        e_ref = reference_euler_deg(t)
        q_ref = euler_to_quat(np.radians(e_ref))
        for v, (bias, noise, drift) in VARIANTS.items():  # what the evaluator publishes
            err = np.array(bias) + noise * self.rng.standard_normal(3)
            err[2] += drift * t
            e = np.radians(e_ref + err)
            q = euler_to_quat(e)
            self.latest_q[v] = q
            self.err_pubs[v].put(AttitudeError(
                **common, variant=v, input_seq=seq, quat_wxyz=tuple(q),
                ref_quat_wxyz=tuple(q_ref), euler_deg=tuple(np.degrees(e)),
                ref_euler_deg=tuple(e_ref), error_deg=tuple(wrap_deg(err)),
                total_deg=min(180.0, float(np.linalg.norm(err))),
                heading_deg=float(wrap_deg(err[2])), inclination_deg=min(
                    180.0, float(np.hypot(err[0], err[1])))))
            self.est_pubs[v].put(AttitudeEstimate(
                **common, variant=v, quat_wxyz=tuple(q), euler_rad=tuple(e), input_seq=seq,
                input_t_device_ns=t_dev, input_t_host_ns=common["t_host_ns"]))
            self.sq_run[v] += err ** 2
            self.window[v].append(err)
        self.n += 1

    def _stats(self, t: float) -> None:
        for v in VARIANTS:
            run = np.sqrt(self.sq_run[v] / max(self.n, 1))
            win = np.array(self.window[v][-int(10 * self.rate_hz):])
            w = np.sqrt((win ** 2).mean(axis=0))

            def rms(r):
                return AngleRms(roll_deg=r[0], pitch_deg=r[1], yaw_deg=r[2],
                                total_deg=float(np.linalg.norm(r)), heading_deg=r[2],
                                inclination_deg=float(np.hypot(r[0], r[1])))
            self.stats_pubs[v].put(EvaluationStats(
                rig=RIG, seq=self.n, t_device_ns=int(t * 1e9), t_host_ns=time.time_ns(),
                variant=v, run=rms(run), window=rms(w), window_s=10.0, n_run=self.n,
                n_window=len(win)))

    def _claims(self, t: float) -> None:
        for v, (tilt, heading, phase) in CLAIMS.items():
            self.state_pubs[v].put(FilterStateSample(
                rig=RIG, seq=self.n, t_device_ns=int(t * 1e9), t_host_ns=time.time_ns(),
                variant=v, input_seq=self.n, phase=phase, gyro_bias_rad_s=(0.0, 0.0, 0.0),
                acc_innovation=0.0, mag_innovation=0.0, mag_disturbed=False,
                acc_disturbed=False, flags=0, time_jumps=0,
                tilt_std_rad=math.radians(tilt), heading_std_rad=math.radians(heading)))

    def _health(self, t: float) -> None:
        for i, (s, pub) in enumerate(self.health_pubs.items()):
            pub.put(ServiceHealth(
                rig=RIG, seq=int(t), t_device_ns=int(t * 1e9), t_host_ns=time.time_ns(),
                service=s, state="running", uptime_s=t + 12.0,
                rates_hz={"in": self.rate_hz, "out": self.rate_hz * (len(VARIANTS) if i else 1)},
                # the evaluator retires every reference, used or not: no problem to show
                counters={"gaps": 0, "errors": 0, **({"refs_retired": 8049, "refs_unused": 0}
                                                    if s == "evaluator" else {})}))

    def _run(self) -> None:
        next_stats = next_health = 0.0
        while not self.stop_event.is_set():
            now = time.monotonic() - self.t0
            while self.n / self.rate_hz <= now:
                self._sample(self.n / self.rate_hz)
            if now >= next_stats:
                self._stats(now)
                self._claims(now)
                next_stats += 0.5
            if now >= next_health:
                self._health(now)
                next_health += 1.0
            time.sleep(0.005)


@pytest.fixture(scope="module")
def dashboard():
    ep = f"tcp/127.0.0.1:{free_port()}"
    dash_bus = open_bus(BusSettings(listen=(ep,)))
    pub_bus = open_bus(BusSettings(connect=(ep,)))
    service = DashboardService(DashboardConfig(rig=RIG, port=0, rate_hz=25.0), dash_bus)
    service.start()
    yield service, pub_bus
    service.stop()
    pub_bus.close()
    dash_bus.close()


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS)
        yield b
        b.close()


def new_page(browser, **page_args):
    """A page and the list its JavaScript errors are collected in."""
    page = browser.new_page(**page_args)
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    return page, errors


def load(page, url: str) -> None:
    """Open the dashboard and wait until it has said something; the moment after lets its
    subscriptions be declared before a test publishes."""
    page.goto(url)
    page.wait_for_function("document.querySelector('#status').textContent.length > 0")
    time.sleep(0.5)


def _quat(page) -> np.ndarray | None:
    text = page.get_attribute("#model", "data-quat")
    return np.array([float(x) for x in text.split(",")]) if text else None


def _rms_cells(page) -> dict[str, str]:
    return page.evaluate("""() => Object.fromEntries([...document.querySelectorAll(
        '#rms tbody tr[data-variant] td[data-field]')].map(td =>
        [td.parentElement.dataset.variant + ':' + td.dataset.field, td.textContent]))""")


def _claim_cells(page) -> dict[str, str]:
    return page.evaluate("""() => Object.fromEntries([...document.querySelectorAll(
        '#rms tbody tr[data-variant] td[data-claim]')].map(td =>
        [td.parentElement.dataset.variant + ':' + td.dataset.claim, td.textContent]))""")


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(quat_angle(quat_multiply(a, quat_conj(b)))))


def test_page_follows_the_bus(dashboard, browser):
    service, pub_bus = dashboard
    page, errors = new_page(browser, viewport={"width": 1400, "height": 980})
    page.goto(service.url)

    # Before any data: the page says so.
    page.wait_for_function("document.querySelector('#status').textContent.length > 0")
    assert "waiting for data" in page.inner_text("#status")
    assert "waiting for data" in page.inner_text("#rms")
    assert page.get_attribute("#model", "data-quat") == ""

    # The camera: NED drawn with z (down) pointing down the screen, seen from the south-east.
    proj = page.evaluate("""() => [[0,0,0],[0,0,1],[1,0,0],[0,1,0],[0,0,-1]].map(
        p => window.triaxDash.project(p))""")
    origin, down, north, east, up = proj
    assert down[1] > origin[1] > up[1], "NED z (down) must point down on screen"
    assert east[2] < north[2], "east must be nearer the camera than north (view from SE)"

    rig = SyntheticRig(pub_bus)
    rig.start()
    try:
        page.wait_for_function("document.body.dataset.state === 'live'", timeout=10_000)
        page.wait_for_function(
            "document.querySelectorAll('#rms tbody tr[data-variant]').length === 3",
            timeout=10_000)
        page.wait_for_function(
            "document.querySelectorAll('#health tbody tr[data-service]').length >= 4",
            timeout=10_000)
        assert page.get_attribute("#model", "data-variant") == "ekf_dcm_ext"  # preferred
        q1, rms1 = _quat(page), _rms_cells(page)
        upd1, t1 = int(page.get_attribute("#model", "data-updates")), time.monotonic()
        assert q1 is not None and rms1
        time.sleep(2.0)
        # The orientation turns (yaw alone turns 40 °/s: 80° in those 2 s) and follows the
        # published one — polled, as a loaded host may hold the page or the rig's thread back
        # for a moment (17° seen once after a fixed 2 s on a fresh clone under load)
        deadline = time.monotonic() + 10.0
        assert wait_for(lambda: _angle_deg(q1, _quat(page)) > 20.0,
                        deadline - time.monotonic()), "not turned"
        assert wait_for(lambda: _angle_deg(_quat(page), rig.latest_q["ekf_dcm_ext"]) < 15.0,
                        deadline - time.monotonic()), "not following"
        rms2 = _rms_cells(page)
        upd2, t2 = int(page.get_attribute("#model", "data-updates")), time.monotonic()
        # Decimated for display: ~25 updates/s, not the bus's 200/s.
        assert 5 <= (upd2 - upd1) / (t2 - t1) <= 40, (upd2 - upd1, t2 - t1)
        # The RMS table changed, holds numbers, and shows all variants' run and window.
        assert rms1 != rms2
        assert len(rms2) == 3 * 12
        assert all(float(x) >= 0 for x in rms2.values())
        # beside them, the σ a variant's covariance claims, once it runs; – without a claim
        assert wait_for(lambda: _claim_cells(page)["ekf_dcm_ext:tilt_deg"] != "–", 10)
        claims = _claim_cells(page)
        assert claims == {"ekf_dcm_ext:heading_deg": "2.50", "ekf_dcm_ext:tilt_deg": "0.90",
                          "madgwick:heading_deg": "–", "madgwick:tilt_deg": "–",
                          "gauss_newton:heading_deg": "–", "gauss_newton:tilt_deg": "–"}, claims
        assert float(rms2["gauss_newton:run.yaw_deg"]) > float(rms2["ekf_dcm_ext:run.yaw_deg"])
        # with a reference nothing changes: the estimates on the bus make no agreement table
        shown = page.evaluate("""() => ({scored: !document.querySelector('#scored').hidden,
            agree: !document.querySelector('#agree').hidden,
            title: document.querySelector('#rms-title').textContent})""")
        assert shown == {"scored": True, "agree": False, "title": "RMS error per variant"}

        # Above the table: which variant leads, and by how much (window totals, as shown)
        lead = page.evaluate("""() => { const l = document.querySelector('#leader');
            const cells = Object.fromEntries([...document.querySelectorAll(
              '#rms tbody tr[data-variant] td[data-field="window.total_deg"]')].map(
              td => [td.parentElement.dataset.variant, Number(td.textContent)]));
            return {text: l.textContent, variant: l.dataset.variant, next: l.dataset.next,
                    ratio: Number(l.dataset.ratio), cells}; }""")
        ranked = sorted(lead["cells"], key=lead["cells"].get)
        assert (lead["variant"], lead["next"]) == (ranked[0], ranked[1]), lead
        assert lead["ratio"] == pytest.approx(
            lead["cells"][ranked[1]] / lead["cells"][ranked[0]], rel=0.03), lead
        assert lead["text"].startswith(f"{ranked[0]} leads: total ")
        assert "RMS over the last 10" in lead["text"]
        assert f"better than the next, {ranked[1]}" in lead["text"], lead["text"]
        # what head. and incl. mean: a tooltip on each header and a legend line under the table
        tips = page.evaluate("""() => Object.fromEntries([...document.querySelectorAll(
            '#rms th[data-f]')].map(th => [th.dataset.f, th.title]))""")
        assert "about the vertical" in tips["heading_deg"]
        assert "tilt" in tips["inclination_deg"] and all(tips.values()), tips
        ctips = page.evaluate("""() => [...document.querySelectorAll('#rms th[data-c]')].map(
            th => th.title)""")
        assert len(ctips) == 2 and all("own covariance claims" in t for t in ctips), ctips
        legend = page.inner_text("#rms-legend")
        assert "heading error, the rotation about the vertical" in legend
        assert "inclination, the tilt error" in legend

        # The selector picks the variant that the 3D model shows.
        page.select_option("#variant", "madgwick")
        page.wait_for_function("document.querySelector('#model').dataset.variant === "
                               "'madgwick'")
        time.sleep(0.3)
        assert _angle_deg(_quat(page), rig.latest_q["madgwick"]) < 15.0
        assert page.get_attribute("#model", "data-ref-quat")

        # Health: every service with its state; the dashboard reports itself too.
        health = page.inner_text("#health")
        for name in ("ingest", "estimate", "evaluator", "dashboard"):
            assert name in health
        assert "running" in health
        # the problems cell: none on a healthy service, and a tooltip that says what it shows
        cell = page.locator("#health tbody tr[data-service='evaluator'] td.small").nth(1)
        assert cell.inner_text() == "none"
        tip = cell.get_attribute("title")
        assert "going wrong" in tip and "refs_retired" in tip and "All counters" in tip

        # Plots have data: the time axis' latest device time moves on.
        t1 = page.evaluate("window.triaxDash.state.tNow")
        assert wait_for(lambda: page.evaluate("window.triaxDash.state.tNow") > t1, 20)

        shot = os.environ.get("TRIAX_DASHBOARD_SCREENSHOT")
        if shot:
            page.select_option("#variant", "ekf_dcm_ext")
            time.sleep(6.0)
            page.screenshot(path=shot, full_page=True)

        # Bad messages are counted, not fatal; a vanished page does not stop the server.
        for _ in range(3):
            pub_bus.put_raw(keys.error(RIG, "broken"), b"{not json")
        page.close()

        def snapshot() -> dict:
            with urllib.request.urlopen(service.url + "api/snapshot", timeout=5) as r:
                return json.loads(r.read())
        assert wait_for(lambda: (s := snapshot()["status"])["invalid"] >= 3
                        and s["clients"] == 0, 20, poll_s=0.2), snapshot()["status"]
        snap = snapshot()
        assert set(snap["variants"]) == set(VARIANTS)
        assert snap["consensus"] is None  # every variant is scored: none in the agreement
        page2 = browser.new_page()
        page2.goto(service.url)
        page2.wait_for_function("document.body.dataset.state === 'live'", timeout=10_000)
        page2.close()
    finally:
        rig.stop()
    assert not errors, errors


# ---- what a newcomer reads: the magnetometer line, plots broken at missing samples -------
def _refusal_of_a_turntable_turning_about_too_few_axes() -> tuple[str, float]:
    """The refusal ingest's self-calibration gives on the simulated TN2-AXYZ turntable (whose
    motion never determines the offsets), and the coverage it had reached."""
    from triax.services.ingest.magcal import AutoCalibrator
    from triax.services.ingest.sim import simulate

    r = simulate("TN2-AXYZ", 50.0, 25.0, seed=0)
    auto = AutoCalibrator()
    for k in range(len(r.t_s)):
        auto.add(r.mag[k], int(r.t_s[k] * 1e9))
    assert auto.refusals and auto.calibration is None
    return auto.last_refusal, auto.coverage


def test_magnetometer_line_says_what_it_waits_for_and_plots_break_at_gaps(browser):
    rig = "dashgap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    dash_bus = open_bus(BusSettings(listen=(ep,)))
    pub_bus = open_bus(BusSettings(connect=(ep,)))
    service = DashboardService(DashboardConfig(rig=rig, port=0, rate_hz=25.0), dash_bus)
    service.start()
    page, errors = new_page(browser, viewport={"width": 1400, "height": 980})
    try:
        load(page, service.url)
        magcal = pub_bus.publisher(MagCalibrationState, keys.magcal(rig), data=False)
        common = dict(rig=rig, mode="auto", min_coverage=0.2)

        def line(n: int, **fields) -> str:
            """The magnetometer line once the page has state n (n_points marks which)."""
            magcal.put(MagCalibrationState(**common, seq=n, t_device_ns=n, t_host_ns=n,
                                           n_points=n, **fields))
            page.wait_for_function(f"window.triaxDash.state.magcal && "
                                   f"window.triaxDash.state.magcal.n_points === {n}")
            return page.inner_text("#magcal")

        text = line(1, state="collecting", coverage=0.12)
        assert "12 % of the sphere of directions seen" in text
        assert "a fit is tried from 20 %" in text and "keep turning" in text, text
        reason, coverage = _refusal_of_a_turntable_turning_about_too_few_axes()
        text = line(2, state="collecting", coverage=coverage, refusals=9, last_refusal=reason)
        # no "waits for 20 %" beside a coverage above it: what it waits for now, and why
        assert "waits for" not in text
        assert "enough to try a fit, but the last one was refused" in text, text
        assert "do not determine the offsets" in text and "another axis" in text, text
        assert "9 fits refused so far" in text
        text = line(3, state="applied", coverage=0.3, fits=1, refusals=9,
                    last_refusal=reason, offset_gauss=(0.025, 0.025, 0.01),
                    matrix=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
                    field_gauss=0.5, rms_residual_gauss=0.0005)
        assert text.startswith("magnetometer calibrated (fit 1, refining)"), text
        assert "refused" not in text and "refused" in page.get_attribute("#magcal", "title")

        # 2 s of samples at 50 Hz, then 5 s of device time missing, then 2 s more
        err_pub = pub_bus.publisher(AttitudeError, keys.error(rig, "madgwick"))
        att_pub = pub_bus.publisher(AttitudeEstimate, keys.attitude(rig, "madgwick"))

        def publish(k: int, t: float, reference: bool = True) -> None:
            e = np.radians(reference_euler_deg(t))
            q = tuple(euler_to_quat(e))
            c = dict(rig=rig, seq=k, t_device_ns=int(t * 1e9), t_host_ns=time.time_ns())
            if reference:  # the evaluator's scored pair (a perfect estimate)
                deg = tuple(np.degrees(e))
                err_pub.put(AttitudeError(**c, variant="madgwick", input_seq=k, quat_wxyz=q,
                                          ref_quat_wxyz=q, euler_deg=deg, ref_euler_deg=deg,
                                          error_deg=(0.0, 0.0, 0.0), total_deg=0.0,
                                          heading_deg=0.0, inclination_deg=0.0))
            else:  # an estimate nobody scores
                att_pub.put(AttitudeEstimate(**c, variant="madgwick", quat_wxyz=q,
                                             euler_rad=tuple(e), input_seq=k,
                                             input_t_device_ns=c["t_device_ns"],
                                             input_t_host_ns=c["t_host_ns"]))

        def gaps() -> list[int]:
            return page.evaluate("() => [...document.querySelectorAll('canvas.plot')].map("
                                 "c => Number(c.dataset.gaps))")

        # an estimate and no reference yet (a board on its own): the page says why no errors
        publish(0, 0.0, reference=False)
        page.wait_for_function("document.querySelector('#leader').textContent.startsWith("
                               "'no reference on the bus')", timeout=10_000)
        for k in range(1, 100):
            publish(k, k / 50.0)
            time.sleep(0.02)
        page.wait_for_function("window.triaxDash.state.tNow > 1.5", timeout=10_000)
        time.sleep(0.3)
        assert gaps() == [0] * 6  # evenly spaced samples: one line each
        for k in range(100, 200):
            publish(k, 5.0 + k / 50.0)
            time.sleep(0.02)
        page.wait_for_function("window.triaxDash.state.tNow > 8.5", timeout=10_000)
        time.sleep(0.3)
        g = gaps()
        # every plot breaks its lines at the gap: the angle plots the estimate's and the
        # reference's, the error plots the estimate's error
        assert all(n >= 1 for n in g) and g[0] >= 2 and g[4] >= 2, g
    finally:
        page.close()
        service.stop()
        pub_bus.close()
        dash_bus.close()
    assert not errors, errors


def _static_dir() -> Path:
    from triax.services.evaluate.dashboard import server
    return server.STATIC_DIR


def test_static_files_need_no_internet():
    for p in _static_dir().iterdir():
        text = p.read_text()
        assert "http://" not in text and "https://" not in text, p.name


# ---- the real pipeline: sim → ingest → estimate → evaluator → dashboard -------------------
def _verbs_available(*verbs: str) -> bool:
    from triax.cli import build_parser
    sub = next(a for a in build_parser()._actions if getattr(a, "choices", None))
    return all(v in sub.choices for v in verbs)


@pytest.mark.slow
@pytest.mark.skipif(not _verbs_available("sim", "ingest", "estimate", "evaluator"),
                    reason="needs the triax sim/ingest/estimate/evaluator verbs")
def test_page_with_the_real_services(browser, tmp_path):
    import subprocess
    import sys

    ep = f"tcp/127.0.0.1:{free_port()}"
    dash_bus = open_bus(BusSettings(listen=(ep,)))
    service = DashboardService(DashboardConfig(rig="realrig", port=0), dash_bus)
    service.start()
    triax = [sys.executable, "-m", "triax.cli"]
    bus = ["--connect", ep, "--listen", "tcp/127.0.0.1:0"]  # listen too, so peers meet
    link = str(tmp_path / "rig")
    procs: list[subprocess.Popen] = []

    def spawn(*args: str) -> None:
        with open(tmp_path / f"{args[0]}-{len(procs)}.log", "w") as log:
            procs.append(subprocess.Popen([*triax, *args], stdout=subprocess.DEVNULL,
                                          stderr=log))
    try:
        spawn("sim", "--pty", link, "--scenario", "TN2-XYZ", "--rate", "100",
              "--duration", "60")
        end = time.monotonic() + 10
        while not os.path.exists(link) and time.monotonic() < end:
            time.sleep(0.05)
        spawn("ingest", "--port", link, "--rig", "realrig", *bus)
        spawn("estimate", "--variant", "madgwick", "--rig", "realrig", *bus)
        spawn("evaluator", "--rig", "realrig", "--publish-hz", "4", *bus)
        page = browser.new_page(viewport={"width": 1400, "height": 980})
        page.goto(service.url)
        page.wait_for_function(
            "document.querySelector('#model').dataset.variant === 'madgwick' && "
            "document.querySelectorAll('#rms tbody tr[data-variant]').length === 1 && "
            "document.body.dataset.state === 'live'", timeout=40_000)
        q1, rms1 = _quat(page), _rms_cells(page)
        time.sleep(2.0)
        # the model turns and the table changes (polled: a loaded host may hold them back)
        assert wait_for(lambda: _angle_deg(q1, _quat(page)) > 1.0
                        and _rms_cells(page) != rms1, 10)
        assert page.get_attribute("#model", "data-ref-quat")
        health = page.inner_text("#health")
        for name in ("ingest", "estimate-madgwick", "evaluator", "dashboard"):
            assert name in health, health
        page.close()
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        service.stop()
        dash_bus.close()


# ---- hostile names from the bus ------------------------------------------------------------
HOSTILE = {
    "variant": '<img src=x onerror="window.__pwned=(window.__pwned||[]).concat(1)">',
    "variant_attr": 'v" onmouseover="window.__pwned=2" data-x="',
    "variant_proto": "__proto__",
    "service": 's"><img src=x onerror="window.__pwned=(window.__pwned||[]).concat(3)">',
    "counter": 'err"><img src=x onerror="window.__pwned=(window.__pwned||[]).concat(4)">',
    "last_error": "<script>window.__pwned=5</script><b>bold</b>",
    "state": 'running stalled" onclick="window.__pwned=6',
}


def _hostile_payloads(rig: str) -> list[tuple[str, bytes]]:
    """Hostile strings in the payloads (the keys themselves only take safe names). Names that
    the schemas bound to the key alphabet go in as raw JSON, as an attacker would send them;
    the free-text error goes in a valid message."""
    now = time.time_ns()
    out = []
    for k, name in enumerate((HOSTILE["variant"], HOSTILE["variant_attr"],
                              HOSTILE["variant_proto"])):
        common = dict(rig=rig, seq=k, t_device_ns=k * 10_000_000, t_host_ns=now)
        rms = AngleRms(roll_deg=1.0 + k, pitch_deg=2.0, yaw_deg=3.0, total_deg=4.0,
                       heading_deg=3.0, inclination_deg=2.0)
        err = codec.from_messages([AttitudeError(
            **common, variant="ok", input_seq=k, quat_wxyz=(1.0, 0.0, 0.0, 0.0),
            ref_quat_wxyz=(1.0, 0.0, 0.0, 0.0), euler_deg=(0.0, 0.0, 0.0),
            ref_euler_deg=(0.0, 0.0, 0.0), error_deg=(0.0, 0.0, 0.0), total_deg=0.0,
            heading_deg=0.0, inclination_deg=0.0)])
        stats = EvaluationStats(**common, variant="ok", run=rms, window=rms, window_s=10.0,
                                n_run=10, n_window=10)
        # the key carries the name when it is one (a key takes no markup)
        part = name if keys.is_name(name) else f"evil{k}"
        out.append((keys.error(rig, part), codec.encode(err.replace(variant=name))))
        out.append((keys.evaluation(rig, part),
                    json.dumps({**stats.model_dump(mode="json"), "variant": name}).encode()))
    health = ServiceHealth(rig=rig, seq=0, t_device_ns=0, t_host_ns=now, service="evil",
                           state="running", counters={"errors": 7}, rates_hz={"samples": 1.0},
                           last_error=HOSTILE["last_error"])
    raw = health.model_dump(mode="json")
    out.append((keys.health(rig, "evil-names"), json.dumps({
        **raw, "service": HOSTILE["service"], "state": HOSTILE["state"],
        "counters": {HOSTILE["counter"]: 7, "__proto__": 1},
        "rates_hz": {HOSTILE["counter"]: 1.0}}).encode()))
    out.append((keys.health(rig, "evil"), health.to_json()))
    return out


def test_hostile_names_from_the_bus_are_shown_as_text(browser):
    """Markup in a variant, service, state or counter name on the bus is refused at the edge
    (counted, never shown); markup in an error text is shown literally. Nothing runs, and no
    element or attribute is added to the page."""
    rig = "dashevil"
    ep = f"tcp/127.0.0.1:{free_port()}"
    dash_bus = open_bus(BusSettings(listen=(ep,)))
    pub_bus = open_bus(BusSettings(connect=(ep,)))
    service = DashboardService(DashboardConfig(rig=rig, port=0), dash_bus)
    service.start()
    page, errors = new_page(browser)
    dialogs: list[str] = []
    page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
    payloads = _hostile_payloads(rig)
    try:
        page.goto(service.url)
        page.wait_for_function("document.querySelector('#status').textContent.length > 0")
        time.sleep(0.5)  # the subscriptions are declared before the data
        for _ in range(3):
            for key, data in payloads:
                pub_bus.put_raw(key, data)
            time.sleep(0.3)
        page.wait_for_function(
            "[...document.querySelectorAll('#health tbody tr[data-service]')]"
            ".some(tr => tr.dataset.service === 'evil')", timeout=10_000)
        page.hover("#rms")
        page.hover("#legend")
        # a click in one step in the page: the table is redrawn every refresh, and under load a
        # mouse click kept finding its cell detached (Playwright waits for a stable element)
        page.locator("#health tbody tr[data-service='evil'] td.state").dispatch_event("click")
        time.sleep(1.0)  # an <img src=x> would have failed to load and fired onerror by now
        state = page.evaluate("""() => ({
            pwned: window.__pwned === undefined ? null : window.__pwned,
            imgs: document.querySelectorAll('img, script:not([src]), #health b').length,
            handlers: [...document.querySelectorAll('*')].filter(e => [...e.attributes].some(
                a => a.name.startsWith('on') || a.name === 'data-x')).length,
            legend: [...document.querySelectorAll('#legend span')].map(s => s.textContent),
            options: [...document.querySelectorAll('#variant option')].map(o => o.textContent),
            rows: document.querySelectorAll('#rms tbody tr[data-variant]').length,
            services: [...document.querySelectorAll('#health tbody tr[data-service]')].map(
                tr => tr.dataset.service),
            health: document.querySelector('#health tbody').textContent,
            body: document.body.textContent,
            protoOk: Object.getPrototypeOf({}) === Object.prototype && ({}).length === undefined,
        })""")
        refused = service._bus_status()["invalid"]
    finally:
        page.close()
        service.stop()
        pub_bus.close()
        dash_bus.close()
    assert state["pwned"] is None and not dialogs
    assert state["imgs"] == 0 and state["handlers"] == 0
    # names with markup were refused: nothing of them reached the page; "__proto__" is a valid
    # name and is shown as one (the page's tables have no prototype to overwrite)
    assert state["rows"] == 1 and state["options"] == ["__proto__"], state
    assert sorted(state["legend"]) == ["__proto__", "reference"]
    assert set(state["services"]) <= {"evil", "dashboard"} and "evil" in state["services"]
    for name in (HOSTILE["variant"], HOSTILE["service"], HOSTILE["counter"], "onerror",
                 "onmouseover", "onclick"):
        assert name not in state["body"], name
    # the error text is shown literally, as text
    assert HOSTILE["last_error"] in state["health"]
    assert state["protoOk"]
    assert not errors, errors
    # 5 hostile-named messages per round, 3 rounds, each counted as invalid
    assert refused >= 3 * 5, refused


def test_no_markup_is_built_from_strings():
    """The page builds its DOM with createElement/textContent only (no innerHTML & co.)."""
    js = (_static_dir() / "dashboard.js").read_text()
    for sink in ("innerHTML", "outerHTML", "insertAdjacentHTML", "document.write", "eval(",
                 "new Function"):
        assert sink not in js, sink
