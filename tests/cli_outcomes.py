"""The command line run as a user runs it, and what it left behind.

A run is checked the same way everywhere: the exit code, the one-line message (the CLI's own
lines: our log lines and glog's are left out), no traceback, the input's sha256, and the output
folder: complete models ``OUT/<k>`` (pycolmap reads them, numbered without a gap, largest
first) or none, and never a ``.tmp-*`` / ``.old-*`` folder.  :func:`run_cli` runs the CLI in a
subprocess (``python -m gpsfm_colmap``); :func:`run_main` and :func:`exit_code` run
``gpsfm_colmap.cli.main`` in this process (the same code path, without the ~1 s start).
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pycolmap

from gpsfm_colmap import cli
from conftest import sha256


def mapper_args(db: Path, out: Path, *extra: str) -> list[str]:
    """``mapper --database_path DB --output_path OUT --quiet`` and ``extra``."""
    return ["mapper", "--database_path", str(db), "--output_path", str(out), "--quiet", *extra]


def run_cli(*args, timeout: float = 600) -> subprocess.CompletedProcess:
    """``python -m gpsfm_colmap ARGS`` in a subprocess, its output captured as text."""
    return subprocess.run([sys.executable, "-m", "gpsfm_colmap", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def exit_code(argv: list[str]) -> int:
    """``cli.main(argv)``'s exit code, whether it returns it or argparse raises SystemExit."""
    try:
        return cli.main(argv)
    except SystemExit as e:
        return int(e.code or 0)


def run_main(capsys, *args) -> tuple[int, str]:
    """``cli.main`` in-process; returns (exit code, stderr)."""
    capsys.readouterr()
    code = exit_code([str(a) for a in args])
    return code, capsys.readouterr().err


def message_lines(stderr: str) -> list[str]:
    """The CLI's own lines (our log lines start with '[HH:MM:SS', glog's with 'W20261212 ')."""
    return [ln for ln in stderr.strip().splitlines()
            if ln and not ln.startswith("[") and not re.match(r"[IWEF]\d{8} ", ln)]


def check_output_folder(out: Path) -> list[pycolmap.Reconstruction]:
    """No temporary folder; every OUT/<k> complete; returns the models (largest first)."""
    if not out.exists():
        return []
    names = sorted(p.name for p in out.iterdir())
    assert not [n for n in names if n.startswith((".tmp-", ".old-"))], names
    models = []
    for k in range(len([n for n in names if n.isdigit()])):
        d = out / str(k)
        assert d.is_dir(), (names, k)  # models are numbered 0..K-1 without a gap
        assert all((d / f).exists() for f in ("cameras.bin", "images.bin", "points3D.bin")), d
        rec = pycolmap.Reconstruction(str(d))
        assert rec.num_reg_images() >= 3
        models.append(rec)
    sizes = [m.num_reg_images() for m in models]
    assert sizes == sorted(sizes, reverse=True), sizes
    return models


def assert_outcome(code: int, stderr: str, expect_code: int, message: str | None,
                   db: Path | None, sha: str | None, out: Path | None,
                   out_existed: bool = False) -> list[pycolmap.Reconstruction]:
    """The run ended with ``expect_code``, no traceback, one ``gpsfm-colmap ...`` line when it
    failed (matching the regular expression ``message``, or the whole stderr matching it when
    it succeeded), ``db`` still has the sha256 ``sha``, and ``out`` holds complete models only
    (none, and no folder unless ``out_existed``, when it failed); returns the models."""
    assert code == expect_code, stderr[-3000:]
    assert "Traceback" not in stderr, stderr[-3000:]
    lines = message_lines(stderr)
    if expect_code != 0:
        assert len(lines) == 1, stderr[-3000:]
        assert lines[0].startswith("gpsfm-colmap "), lines
    if message is not None:
        text = lines[0] if expect_code != 0 else stderr
        assert re.search(message, text, re.IGNORECASE | re.DOTALL), (message, stderr[-3000:])
    if db is not None and sha is not None:
        assert sha256(db) == sha
    models: list = []
    if out is not None:
        models = check_output_folder(out)
        if expect_code != 0 and not out_existed:
            assert not out.exists(), sorted(out.iterdir())
    return models
