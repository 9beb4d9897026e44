"""What the shipped (tuned) defaults must keep: ekf_dcm_ext's magnetic rejection is active (the
thesis's filter followed a magnet fully while ``mag_disturbed_noise`` equalled ``mag_noise``)."""

from __future__ import annotations

import numpy as np
from test_eskf import _disturbed, heading_err_deg
from test_filters import M_NED, RATE
from triax.services.estimate import Flag, make_filter
from triax.services.estimate.variants.ekf_dcm_ext import DcmExtParams


def test_ekf_dcm_ext_rejects_a_magnet_by_default():
    p = DcmExtParams()
    assert p.mag_disturbed_noise > 3 * p.mag_noise
    magnet = np.array([0.3, 0.1, 0.35])  # norm +60 %, dip +25°: detected

    def field(t):
        return M_NED + magnet if 20.0 <= t < 30.0 else M_NED

    gyr, acc, mag, q, t = _disturbed(field, seconds=40.0)
    during = (t >= 20.0) & (t < 30.0)
    on = make_filter("ekf_dcm_ext", RATE).run(gyr, acc, mag)
    off = make_filter("ekf_dcm_ext", RATE, {"mag_disturbed_noise": p.mag_noise}).run(
        gyr, acc, mag)
    assert (on.flags[during] & Flag.MAG_DISTURBED).mean() > 0.9
    e_on = heading_err_deg(on.quat[during], q[during]).max()
    e_off = heading_err_deg(off.quat[during], q[during]).max()
    assert e_on < 0.5 * e_off, (e_on, e_off)


def test_acc_nis_gate_is_off_by_default_and_a_tight_gate_rejects():
    """``acc_nis_gate``: 0 (off) by default, nothing gated; a gate below every triple's NIS
    leaves the accelerometer out (flag ACC_REJECTED) and the NIS is still kept."""
    from triax.services.estimate.variants.ekf_dcm import DcmParams

    assert DcmParams().acc_nis_gate == DcmExtParams().acc_nis_gate == 0.0
    gyr, acc, mag, q, t = _disturbed(lambda t: M_NED, seconds=20.0)
    for name in ("ekf_dcm", "ekf_dcm_ext"):
        base = make_filter(name, RATE).run(gyr, acc, mag)
        assert not (base.flags & Flag.ACC_REJECTED).any()
        f = make_filter(name, RATE, {"acc_nis_gate": 1e-9})
        tight = f.run(gyr, acc, mag)
        assert (tight.flags & Flag.ACC_REJECTED).mean() > 0.5, name
        assert f.state().acc_nis > 1e-9
