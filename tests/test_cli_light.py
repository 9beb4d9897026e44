"""The command line's usage paths are light (issue 17): `triax --help` and a mistyped verb import
none of the services' dependencies, a verb imports its own module only, and the table that
answers them says what the modules register."""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys

import pytest

from triax.cli import VERB_MODULES, VERBS

HEAVY = ("numba", "zenoh", "pydantic", "numpy", "scipy", "mcap", "foxglove", "matplotlib")

PROBE = r"""
import json, sys
from triax.cli import main
heavy = sys.argv.pop(1).split(",")
try:
    code = main(sys.argv[1:])
except SystemExit as exc:
    code = exc.code
print(json.dumps({"code": code, "loaded": sorted(m for m in heavy if m in sys.modules)}),
      file=sys.stderr)
"""


def _probe(*argv: str) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE, ",".join(HEAVY), *argv],
                         capture_output=True, text=True, timeout=120)
    return json.loads(out.stderr.strip().splitlines()[-1])


@pytest.mark.parametrize("argv", [["--help"], ["frobnicate"], [], ["--version"]],
                         ids=["--help", "mistyped verb", "no verb", "--version"])
def test_usage_paths_import_no_service_dependency(argv):
    seen = _probe(*argv)
    assert seen["code"] in (0, 2)
    assert seen["loaded"] == [], seen


@pytest.mark.parametrize("verb", ["estimate", "evaluator", "record", "ingest", "dashboard",
                                  "foxglove", "up", "router", "sim"])
def test_a_verbs_help_compiles_no_filter(verb):
    """No process of `triax up` but the estimators imports numba, not even to parse."""
    seen = _probe(verb, "--help")
    assert seen["code"] == 0
    assert "numba" not in seen["loaded"], seen


def test_the_verb_table_is_what_the_modules_register():
    registered = {}
    for name in VERB_MODULES:
        sub = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(name).register(sub)
        for action in sub._choices_actions:
            registered[action.dest] = (name, action.help)
    assert registered == VERBS
    assert list(registered) == list(VERBS)  # the order of `triax --help`


def test_help_lists_every_verb_with_its_summary():
    from triax.cli import build_parser

    lazy = build_parser(()).format_help()
    assert lazy == build_parser().format_help()
