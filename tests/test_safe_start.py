"""Safe start (issue 20 item 4): `triax up` ran every service as `python -m triax.cli` from the
current folder, so a file there named like a standard module (`http.py`) was imported by every
service — a crash loop, and code execution for whoever could write to that folder. Now the
services start with `python -P`: a planted module is never imported, a killed service restarts
cleanly."""

from __future__ import annotations

import os
import re
import shutil
import signal
import sys
from pathlib import Path

import pytest
from support import UpRun, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.bus]


def test_a_module_planted_where_up_starts_is_never_imported(tmp_path):
    here = tmp_path / "cwd"
    here.mkdir()
    marker = tmp_path / "planted-ran"
    for name in ("http", "json", "numbers"):  # shadows of modules every service imports
        (here / f"{name}.py").write_text(f"open({str(marker)!r}, 'a').write('{name}\\n')\n"
                                         "raise SystemExit('a planted module ran')\n")
    # the entry point a user runs (python -m from this folder would import it in up itself)
    triax = shutil.which("triax", path=str(Path(sys.executable).parent))
    assert triax, "the triax entry point is not installed next to this interpreter"
    up = UpRun(tmp_path / "rec", "ss1", "--variants", "madgwick", cwd=here, command=[triax])
    try:
        up.wait_running()
        svc = "estimate-madgwick"
        os.kill(up.pid(svc), signal.SIGKILL)
        assert wait_for(lambda: len(re.findall(rf"{svc} \| started", up.text)) == 2, 60), \
            up.text[-3000:]
        n = len(up.lines)
        assert wait_for(lambda: re.search(rf"{svc} \| triax estimate:", "".join(up.lines[n:])),
                        120), up.text[-3000:]
        assert up.proc.poll() is None
    finally:
        code = up.stop()
    assert code == 0, up.text[-3000:]
    assert not marker.exists(), marker.read_text()
    assert "a planted module ran" not in up.text
