"""The benchmark scripts (scripts/benchmarks/) as a user starts them: each answers --help, and
they find the shared data where the tests do (``$GPSFM_SHARED_DATA``, README)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO

BENCHMARKS = REPO / "scripts" / "benchmarks"
SCRIPTS = sorted(p for p in BENCHMARKS.glob("*.py") if not p.name.startswith("_"))


def test_there_are_benchmarks():
    assert len(SCRIPTS) >= 8


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.stem)
def test_each_benchmark_answers_help(script):
    r = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True,
                       timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "usage:" in r.stdout


@pytest.mark.parametrize("layout", ["data", "shared"])
def test_benchmarks_find_the_shared_data_where_the_tests_do(tmp_path, layout):
    """``GPSFM_SHARED_DATA`` names the ``data`` folder, or the ``shared`` folder holding it."""
    data = tmp_path / "elsewhere" / "data"
    (data / "strecha").mkdir(parents=True)
    env = dict(os.environ, GPSFM_SHARED_DATA=str(data if layout == "data" else data.parent))
    code = "import _common, efns_strecha; print(_common.SHARED_DATA)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120, cwd=BENCHMARKS, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    assert Path(r.stdout.strip()) == data
