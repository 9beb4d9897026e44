"""The dashboard with a user's own IMU, in a real headless Chromium: estimates of our variants
and of the board's own filter (variant ``board``), and no reference — so no statistics. The
page shows every variant's attitude, an empty error table, and raises nothing."""

from __future__ import annotations

import time

import numpy as np

# the browser tests' fixtures (a dashboard service of its own here) and skip conditions
from test_dashboard_browser import RIG, browser, dashboard, pytestmark  # noqa: F401
from triax.schemas import AttitudeEstimate, ServiceHealth, keys

from triax.conventions import euler_to_quat, quat_to_euler

VARIANTS = ("madgwick", "ekf_dcm", "board")


def test_own_imu_without_reference_shows_every_variant_and_no_error(dashboard,  # noqa: F811
                                                                     browser):  # noqa: F811
    service, pub_bus = dashboard
    pubs = {v: pub_bus.publisher(AttitudeEstimate, keys.attitude(RIG, v)) for v in VARIANTS}
    health = pub_bus.publisher(ServiceHealth, keys.health(RIG, "ingest"), data=False)
    page = browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    try:
        page.goto(service.url)
        page.wait_for_function("document.querySelector('#status').textContent.length > 0")
        time.sleep(0.5)
        for i in range(400):
            t = i * 10_000_000
            for k, v in enumerate(VARIANTS):
                q = euler_to_quat(np.deg2rad([5.0 * k, 0.0, 0.2 * i]))
                pubs[v].put(AttitudeEstimate(
                    rig=RIG, seq=i, t_device_ns=t, t_host_ns=time.time_ns(), variant=v,
                    quat_wxyz=tuple(q), euler_rad=tuple(quat_to_euler(q)), input_seq=i,
                    input_t_device_ns=t, input_t_host_ns=time.time_ns()))
            if i % 100 == 0:
                health.put(ServiceHealth(
                    rig=RIG, seq=i // 100, t_device_ns=t, t_host_ns=time.time_ns(),
                    service="ingest", state="running",
                    counters={"bad_input": 3, "bad_lines": 3, "errors": 0}))
            time.sleep(0.004)
        page.wait_for_function(
            "document.querySelectorAll('#variant option').length === 3", timeout=10_000)
        state = page.evaluate("""() => ({
            options: [...document.querySelectorAll('#variant option')].map(o => o.value),
            legend: [...document.querySelectorAll('#legend span')].map(s => s.textContent),
            rows: document.querySelectorAll('#rms tbody tr[data-variant]').length,
            quat: document.querySelector('#model').getAttribute('data-quat'),
        })""")
    finally:
        page.close()
    assert sorted(state["options"]) == sorted(VARIANTS), state
    assert "board" in state["legend"]
    assert state["quat"]  # an attitude is drawn
    assert state["rows"] == 0  # nothing scored: no error rows (not rows of blanks)
    assert not errors, errors
