"""The command line as a user meets it: exit codes, one-line errors, no tracebacks."""

from __future__ import annotations

import sqlite3
import subprocess
import sys

from conftest import make_synthetic_database, sha256, shared_path


def run_cli(*args, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "gpsfm_colmap", *map(str, args)],
        capture_output=True, text=True, timeout=timeout,
    )


def test_help_lists_commands():
    r = run_cli("--help")
    assert r.returncode == 0
    for cmd in ("inspect", "mapper", "demo"):
        assert cmd in r.stdout


def test_inspect_fountain():
    path = shared_path("strecha", "fountain-P11", "database.db")
    before = sha256(path)
    r = run_cli("inspect", "--database_path", path)
    assert r.returncode == 0, r.stderr
    assert "Images: 11" in r.stdout
    assert "Verified pairs: 55" in r.stdout
    assert "SIMPLE_RADIAL 3072x2048" in r.stdout
    assert "1 component(s); sizes: 11" in r.stdout
    assert sha256(path) == before


def test_inspect_4x_database(tmp_path):
    path = tmp_path / "syn.db"
    make_synthetic_database(path, num_images=9, num_points=50)
    before = sha256(path)
    r = run_cli("inspect", "--database_path", path)
    assert r.returncode == 0, r.stderr
    assert "COLMAP 4.x schema" in r.stdout
    assert "Images: 9" in r.stdout
    assert "Verified pairs: 36" in r.stdout
    assert sha256(path) == before


def _bad_inputs(tmp_path):
    (tmp_path / "empty.db").write_bytes(b"")
    (tmp_path / "text.db").write_text("not a database at all, just some text")
    con = sqlite3.connect(tmp_path / "other.db")
    con.execute("CREATE TABLE foo (x)")
    con.commit()
    con.close()
    src = tmp_path / "good.db"
    make_synthetic_database(src, num_images=5, num_points=40)
    blob = src.read_bytes()
    (tmp_path / "truncated.db").write_bytes(blob[: len(blob) // 3])
    (tmp_path / "head.db").write_bytes(blob[:50])
    return {
        "missing": (tmp_path / "missing.db", "does not exist"),
        "directory": (tmp_path, "directory"),
        "empty": (tmp_path / "empty.db", "empty"),
        "not sqlite": (tmp_path / "text.db", "not an SQLite file"),
        "not colmap": (tmp_path / "other.db", "not a COLMAP database"),
        "truncated": (tmp_path / "truncated.db", ""),
        "truncated header": (tmp_path / "head.db", "truncated"),
    }


def test_bad_inputs_exit_2_with_one_line(tmp_path):
    for case, (path, message) in _bad_inputs(tmp_path).items():
        r = run_cli("inspect", "--database_path", path)
        assert r.returncode == 2, (case, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1, (case, r.stderr)
        assert "Traceback" not in r.stderr
        assert message in lines[0], (case, lines[0])


def test_unknown_option_exits_2():
    r = run_cli("inspect", "--no_such_option")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
