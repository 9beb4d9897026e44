"""The dashboard with a user's own IMU, in a real headless Chromium: estimates of our variants
and of the board's own filter (variant ``board``), and no reference — so no statistics. The
page shows every variant's attitude, no error rows, and in their place the agreement table:
each variant against the consensus of the others, under its labelled header — and raises
nothing."""

from __future__ import annotations

import time

import numpy as np

# the browser tests' fixtures (a dashboard service of its own here) and skip conditions
from test_dashboard_browser import (  # noqa: F401
    RIG,
    browser,
    dashboard,
    load,
    new_page,
    pytestmark,
)
from triax.schemas import AttitudeEstimate, ServiceHealth, keys

from triax.conventions import euler_to_quat, quat_to_euler

VARIANTS = ("madgwick", "ekf_dcm", "board")


def test_own_imu_without_reference_shows_every_variant_and_their_agreement(
        dashboard, browser):  # noqa: F811
    """Roll offsets 0°, 5°, 10° (madgwick, ekf_dcm, board), the same yaw: ekf_dcm is the
    chordal mean of the other two (deviation ≈ 0), each of the others is 7.5° from the mean of
    the rest."""
    service, pub_bus = dashboard
    pubs = {v: pub_bus.publisher(AttitudeEstimate, keys.attitude(RIG, v)) for v in VARIANTS}
    health = pub_bus.publisher(ServiceHealth, keys.health(RIG, "ingest"), data=False)
    page, errors = new_page(browser)
    try:
        load(page, service.url)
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
        page.wait_for_function("""() => {
            const rows = document.querySelectorAll('#agreement tbody tr[data-variant]');
            return rows.length === 3 && [...rows].every(r => Number.isFinite(parseFloat(
                r.querySelector('td[data-field="total_deg"]').textContent)));
        }""", timeout=15_000)
        state = page.evaluate("""() => ({
            options: [...document.querySelectorAll('#variant option')].map(o => o.value),
            legend: [...document.querySelectorAll('#legend span')].map(s => s.textContent),
            rows: document.querySelectorAll('#rms tbody tr[data-variant]').length,
            rmsHidden: document.querySelector('#scored').hidden,
            agreeVisible: !document.querySelector('#agree').hidden &&
                document.querySelector('#agreement').offsetParent !== null,
            title: document.querySelector('#rms-title').textContent,
            note: document.querySelector('#agree-note').textContent,
            spread: document.querySelector('#agree-spread').textContent,
            apart: document.querySelector('#agree-spread').dataset.apart,
            table: Object.fromEntries([...document.querySelectorAll(
                '#agreement tbody tr[data-variant]')].map(r => [r.dataset.variant,
                Object.fromEntries([...r.querySelectorAll('td[data-field]')].map(
                    td => [td.dataset.field, td.textContent]))])),
            quat: document.querySelector('#model').getAttribute('data-quat'),
        })""")
    finally:
        page.close()
    assert sorted(state["options"]) == sorted(VARIANTS), state
    assert "board" in state["legend"]
    assert state["quat"]  # an attitude is drawn
    assert state["rows"] == 0  # nothing scored: no error rows (not rows of blanks)
    assert state["rmsHidden"] and state["agreeVisible"], state
    assert state["title"] == "Agreement between variants"
    assert " ".join(state["note"].split()) == \
        "no reference: each variant against the consensus of the others — agreement, not accuracy"
    assert sorted(state["table"]) == sorted(VARIANTS), state["table"]
    table = {v: {f: float(x) for f, x in row.items()} for v, row in state["table"].items()}
    for v in ("madgwick", "board"):  # 7.5° of roll from the mean of the other two
        assert abs(table[v]["roll_deg"] - 7.5) < 0.1, table
        assert abs(table[v]["total_deg"] - 7.5) < 0.1, table
        assert table[v]["pitch_deg"] < 0.1 and table[v]["yaw_deg"] < 0.1, table
    assert table["ekf_dcm"]["total_deg"] < 0.1, table  # the midpoint of the others
    assert all(row["n_run"] > 100 for row in table.values()), table
    assert "spread across the variants" in state["spread"], state["spread"]
    assert state["apart"] in ("madgwick", "board"), state
    assert not errors, errors


def test_agreement_of_names_a_page_must_not_trust_and_samples_lost(browser):  # noqa: F811
    """Variant names that are also names of JavaScript's object machinery (``__proto__``,
    ``constructor``, ``toString``) are just rows of the agreement table, shown as text; one
    variant that loses every fourth sample shows them as missing, paired by input_seq (its
    deviation stays that of its offset: 6° of yaw against two that agree)."""
    import os

    from test_dashboard_browser import (
        BusSettings,
        DashboardConfig,
        DashboardService,
        free_port,
        open_bus,
    )

    rig = "dashbyo2"
    names = ("__proto__", "constructor", "toString")
    ep = f"tcp/127.0.0.1:{free_port()}"
    dash_bus = open_bus(BusSettings(listen=(ep,)))
    pub_bus = open_bus(BusSettings(connect=(ep,)))
    service = DashboardService(DashboardConfig(rig=rig, port=0), dash_bus)
    service.start()
    pubs = {v: pub_bus.publisher(AttitudeEstimate, keys.attitude(rig, v)) for v in names}
    page, errors = new_page(browser, viewport={"width": 1400, "height": 980})
    try:
        load(page, service.url)
        for i in range(400):
            t = i * 10_000_000
            for v in names:
                if v == "toString" and i % 4 == 3:
                    continue  # lost
                yaw = 1.5 * i + (6.0 if v == "toString" else 0.0)  # wraps through ±180°
                q = euler_to_quat(np.deg2rad([10.0, -5.0, yaw]))
                pubs[v].put(AttitudeEstimate(
                    rig=rig, seq=i, t_device_ns=t, t_host_ns=time.time_ns(), variant=v,
                    quat_wxyz=tuple(q), euler_rad=tuple(quat_to_euler(q)), input_seq=i,
                    input_t_device_ns=t, input_t_host_ns=time.time_ns()))
            time.sleep(0.004)
        page.wait_for_function("""() => {
            const rows = document.querySelectorAll('#agreement tbody tr[data-variant]');
            return rows.length === 3 && [...rows].every(r => parseInt(
                r.querySelector('td[data-field="n_run"]').textContent) > 0);
        }""", timeout=15_000)
        # the last input_seqs are scored once they waited, and sent without new estimates
        page.wait_for_function("""() => [...document.querySelectorAll(
            '#agreement tbody tr[data-variant] td[data-field="n_run"]')].map(
            td => parseInt(td.textContent)).sort().join() === '300,400,400'""", timeout=10_000)
        shot = os.environ.get("TRIAX_DASHBOARD_SCREENSHOT_BYO")
        if shot:
            page.screenshot(path=shot, full_page=True)
        state = page.evaluate("""() => ({
            table: [...document.querySelectorAll('#agreement tbody tr[data-variant]')].map(
                r => [r.dataset.variant, Object.fromEntries([...r.querySelectorAll(
                    'td[data-field]')].map(td => [td.dataset.field, td.textContent]))]),
            names: [...document.querySelectorAll('#agreement tbody tr td:first-child')].map(
                td => td.textContent),
            apart: document.querySelector('#agree-spread').dataset.apart,
            protoOk: Object.getPrototypeOf({}) === Object.prototype,
        })""")
    finally:
        page.close()
        service.stop()
        pub_bus.close()
        dash_bus.close()
    assert sorted(state["names"]) == sorted(names), state
    # (as [name, cells] pairs: a "__proto__" key would not survive the trip as an object's)
    table = {v: {f: float(x) for f, x in row.items()} for v, row in state["table"]}
    lossy = table["toString"]
    assert lossy["missing"] == 100 and lossy["n_run"] == 300, table  # every 4th of 400
    assert abs(lossy["yaw_deg"] - 6.0) < 0.1 and abs(lossy["total_deg"] - 6.0) < 0.1, table
    for v in ("__proto__", "constructor"):
        # 300 samples against the other and toString (3° from their mean), 100 against the
        # other alone (0°)
        assert abs(table[v]["total_deg"] - 3.0 * (300 / 400) ** 0.5) < 0.1, table
        assert table[v]["missing"] == 0 and table[v]["n_run"] == 400, table
    assert state["apart"] == "toString" and state["protoOk"], state
    assert not errors, errors
