"""A newcomer's path: every verb explains itself and every option; `triax sim --list`
describes the thesis's scenarios."""

from __future__ import annotations

import argparse
import re
import subprocess
import sys

import pytest
from triax.services.ingest.sim import SCENARIOS

from triax.cli import build_parser


def _verbs(parser, path=()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                yield (*path, name), sub, helps.get(name)
                yield from _verbs(sub, (*path, name))


VERBS = list(_verbs(build_parser()))


def test_every_verb_is_there():
    names = {" ".join(p) for p, _, _ in VERBS}
    assert {"up", "status", "ingest", "sim", "calibrate mag", "estimate", "evaluate",
            "evaluator", "record", "inspect", "report", "replay", "import", "dashboard",
            "foxglove", "router", "bench"} <= names


@pytest.mark.parametrize(("path", "parser", "help_line"), VERBS,
                         ids=[" ".join(p) for p, _, _ in VERBS])
def test_verb_has_a_one_line_summary_a_description_and_help_for_every_option(
        path, parser, help_line):
    assert help_line and "\n" not in help_line and len(help_line) <= 80, help_line
    assert parser.description and len(parser.description.split()) >= 8, \
        f"triax {' '.join(path)} --help has no description"
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        name = "/".join(action.option_strings) or action.dest
        assert action.help and action.help != argparse.SUPPRESS, \
            f"triax {' '.join(path)}: {name} has no help"


def test_sim_list_describes_each_scenario():
    out = subprocess.run([sys.executable, "-m", "triax.cli", "sim", "--list"],
                         capture_output=True, text=True, check=True, timeout=60).stdout
    blocks = re.split(r"\n(?=TN2-)", out)[1:]
    assert [b.split(":")[0] for b in blocks] == list(SCENARIOS)
    for block in blocks:
        name = block.split(":")[0]
        scn = SCENARIOS[name]
        assert scn.description in block
        # each moving axis: which one, its amplitude and its rate
        for axis, motion in zip("xyz", (scn.x, scn.y, scn.z), strict=True):
            if getattr(motion, "amp_deg", None):
                assert re.search(rf"\n    {axis} ±{motion.amp_deg:g}° at .* Hz.*°/s", block), \
                    (name, axis, block)
            elif getattr(motion, "rate_dps", None):
                assert f"{axis} turning at {motion.rate_dps:g}°/s" in block
        roll, pitch, yaw = scn.thesis_rms_deg
        assert f"{roll:.2f} / {pitch:.2f} / {yaw:.2f}°" in block
    assert all(len(line) <= 100 for line in out.splitlines())
