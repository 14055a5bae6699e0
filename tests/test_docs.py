"""docs/options.md lists the options the code has (its tables are printed by a script)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("what", ["mapper", "python"])
def test_options_doc_matches_the_code(what):
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "options_table.py"), what],
                         capture_output=True, text=True, check=True).stdout
    doc = (ROOT / "docs" / "options.md").read_text()
    missing = [line for line in out.splitlines() if line.startswith("| `") and line not in doc]
    assert not missing, ("docs/options.md is out of date; regenerate it with "
                         f"scripts/options_table.py {what}. First differing row: {missing[0]}")
