"""Interrupting the mapper (Ctrl-C, SIGTERM) at any moment: the exit status 128 + signal and
one line, no traceback, the database unchanged, no temporary file left, and the output folder
holds complete models or none (a signal during the write is held until the models are complete).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pycolmap
import pytest

from cli_outcomes import check_output_folder, mapper_args, message_lines
from conftest import sha256, shared_path


# -- Ctrl-C while the modules import: exit 130, no traceback --------------------------------------
def _interrupt(argv: list[str], delay: float, ready: bool) -> subprocess.CompletedProcess:
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        if ready:  # the child says when the console script's import is done
            assert p.stderr.readline() == "ready\n"
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return subprocess.CompletedProcess(argv, p.returncode, out, err)


# What the console script `gpsfm-colmap` runs (pip's wrapper), telling when main() starts.
_CONSOLE_SCRIPT = ("import sys\nfrom gpsfm_colmap.cli import main\nsys.stderr.write('ready\\n')\n"
                   "sys.stderr.flush()\nsys.exit(main(sys.argv[1:]))")


@pytest.mark.parametrize("delay", [0.02, 0.1, 0.3])
def test_ctrl_c_while_the_modules_import(synthetic_db, tmp_path, delay):
    db, _ = synthetic_db
    out = tmp_path / "sparse"
    r = _interrupt([sys.executable, "-c", _CONSOLE_SCRIPT, *mapper_args(db, out)], delay,
                   ready=True)
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == 130, r.stderr
    assert "interrupted" in r.stderr, r.stderr
    assert not (out / "0").exists()


def test_ctrl_c_early_in_python_m(synthetic_db, tmp_path):
    db, _ = synthetic_db
    out = tmp_path / "sparse"
    r = _interrupt([sys.executable, "-m", "gpsfm_colmap", *mapper_args(db, out)], 0.6,
                   ready=False)
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == 130, r.stderr
    assert not (out / "0").exists()


# -- a signal at each stage of the mapper, and during the write -----------------------------------
def _interrupt_at(db: Path, out: Path, trigger: str, sig: int,
                  tmpdir: Path) -> tuple[int, str, float]:
    """Start the mapper (temporary files in ``tmpdir``), send ``sig`` when a stderr line
    contains ``trigger``."""
    tmpdir.mkdir()
    p = subprocess.Popen([sys.executable, "-m", "gpsfm_colmap", "mapper", "--database_path",
                          str(db), "--output_path", str(out)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "TMPDIR": str(tmpdir)})
    lines = []
    sent = None
    try:
        assert p.stderr is not None
        for line in p.stderr:
            lines.append(line)
            if sent is None and trigger in line:
                p.send_signal(sig)
                sent = time.monotonic()
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert sent is not None, f"stage {trigger!r} never logged:\n{''.join(lines)[-2000:]}"
    return p.returncode, "".join(lines), time.monotonic() - sent


SIGNAL_CASES = [
    (signal.SIGTERM, "read database ..."),
    (signal.SIGINT, "EFNS fundamental matrices ..."),
    (signal.SIGTERM, "] ba ..."),  # projective bundle adjustment
    (signal.SIGINT, "metric refinement ..."),
    (signal.SIGTERM, "Summary:"),  # just before the models are written
]


@pytest.mark.parametrize("sig, trigger", SIGNAL_CASES,
                         ids=[f"{s.name}@{t.strip('] .')}" for s, t in SIGNAL_CASES])
def test_signal_at_each_stage(tmp_path, sig, trigger):
    db = shared_path("strecha", "fountain-P11", "database.db")
    wal = db.with_name(db.name + "-wal")
    before = (sha256(db), sha256(wal) if wal.exists() else None)
    out = tmp_path / "out"
    code, err, latency = _interrupt_at(db, out, trigger, sig, tmp_path / "tmp")
    assert (sha256(db), sha256(wal) if wal.exists() else None) == before
    assert latency < 20, latency
    assert "Traceback" not in err, err[-3000:]
    models = check_output_folder(out)
    assert list((tmp_path / "tmp").iterdir()) == []  # the sanitized copy etc. are gone
    lines = message_lines(err)
    if code == 0:  # the signal came after the last model was in place
        assert trigger == "Summary:" and len(models) == 1
        return
    assert code == 128 + sig, err[-2000:]
    assert len(lines) == 1, err[-2000:]
    word = "interrupted" if sig == signal.SIGINT else "terminated by SIGTERM"
    assert word in lines[0] and "database was not changed" in lines[0], lines
    if trigger != "Summary:":
        assert not out.exists() or not any(out.iterdir())
    else:
        assert len(models) in (0, 1)  # complete or absent, whichever side of the write


def test_signal_during_write_is_held_until_models_are_complete(tmp_path, monkeypatch):
    from gpsfm_colmap.io import model_writer

    recs = []
    for _ in range(2):
        rec = pycolmap.Reconstruction()
        rec.add_camera(pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 100, 64, 48))
        recs.append(rec)
    calls = []

    original = pycolmap.Reconstruction.write_binary

    def write_and_interrupt(self, path):
        calls.append(path)
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C in the middle of model 0
            time.sleep(0.05)
        original(self, path)

    monkeypatch.setattr(pycolmap.Reconstruction, "write_binary", write_and_interrupt)
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(KeyboardInterrupt):
        model_writer.write_models(recs, out)
    assert len(calls) == 2  # both models were finished before the interrupt was acted on
    assert sorted(p.name for p in out.iterdir()) == ["0", "1"]
