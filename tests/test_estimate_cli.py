"""``triax estimate``'s own options, checked before any bus is opened: ``--mag-delay-s`` reaches
the filter as its ``mag_delay_s`` (over ``--params``), is refused for a peer and out of range."""

from __future__ import annotations

import pytest
from triax.services.estimate.cli import _with_mag_delay, check_estimate
from triax.services.estimate.service import EstimatorCore

from triax.cli import build_parser


def _args(*argv):
    return build_parser(("triax.services.estimate.cli",)).parse_args(["estimate", *argv])


def _core(args) -> EstimatorCore:
    from triax.services.estimate.service import load_params

    params = _with_mag_delay(args, load_params(args.variant, args.params, args.param))
    return EstimatorCore(args.variant, args.rig, args.rate, params)


def test_mag_delay_reaches_the_filter_over_its_params_file(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text("[madgwick]\nmag_delay_s = 0.02\nbeta_rad_s = 0.05\n")
    args = _args("--variant", "madgwick", "--params", str(f), "--mag-delay-s", "0.04")
    assert check_estimate(args) is None
    core = _core(args)
    assert core.filter.params.mag_delay_s == 0.04  # the option wins over the file
    assert core.filter.params.beta_rad_s == 0.05  # and the file's other fields stay
    plain = _core(_args("--variant", "madgwick", "--params", str(f)))
    assert plain.filter.params.mag_delay_s == 0.02
    assert plain.params_hash != core.params_hash  # the estimates say which delay made them


@pytest.mark.parametrize("argv, error", [
    (("--variant", "vqf", "--mag-delay-s", "0.01"), "vqf is a peer"),
    (("--variant", "eskf", "--mag-delay-s", "0.2"), "cannot build eskf"),
    (("--variant", "eskf", "--mag-delay-s", "-0.01"), "cannot build eskf"),
])
def test_mag_delay_is_refused_where_it_cannot_be_honoured(argv, error):
    problem = check_estimate(_args(*argv))
    assert problem is not None and error in problem, problem
