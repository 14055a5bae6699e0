"""The command line as a user meets it: its commands, flags as COLMAP's (0/1 or alone, never
abbreviated, an unknown one named with the nearest), one error prefix per command, exit codes,
no tracebacks."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from gpsfm_colmap.cli import build_parser, main
from cli_outcomes import exit_code, mapper_args, run_cli
from conftest import make_synthetic_database, sha256, shared_path


# -- commands -------------------------------------------------------------------------------------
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


# -- flags: COLMAP's 0/1 or a bare flag; the overwrite hint works as printed ----------------------
def test_overwrite_hint_works_as_printed(synthetic_db, tmp_path, capsys):
    db, _ = synthetic_db
    out = tmp_path / "sparse"
    assert main(mapper_args(db, out)) == 0
    capsys.readouterr()
    assert main(mapper_args(db, out)) == 2
    err = capsys.readouterr().err
    hint = re.search(r"pass (--overwrite(?: [01])?)", err)
    assert hint, err
    assert exit_code(mapper_args(db, out, *hint.group(1).split())) == 0, \
        capsys.readouterr().err
    assert (out / "0").is_dir()


def test_boolean_flags_take_0_1_or_stand_alone(tmp_path):
    parser = build_parser()
    base = ["mapper", "--database_path", "db", "--output_path", "out"]
    assert parser.parse_args(base).overwrite == 0
    assert parser.parse_args(base + ["--overwrite"]).overwrite
    assert parser.parse_args(base + ["--overwrite", "1"]).overwrite
    assert not parser.parse_args(base + ["--overwrite", "0"]).overwrite
    args = parser.parse_args(base + ["--use_efns", "--seed", "3"])  # bare flag, then another
    assert args.use_efns and args.seed == 3
    with pytest.raises(SystemExit):
        parser.parse_args(base + ["--overwrite", "2"])


# -- no abbreviations, unknown flags named first, one prefix --------------------------------------
def test_unknown_option_exits_2():
    r = run_cli("inspect", "--no_such_option")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr


def test_unknown_flag_is_named_first(synthetic_db, tmp_path, capsys):
    db, _ = synthetic_db
    rc = exit_code(["mapper", "--databse_path", str(db), "--output_path", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2
    assert err == ("gpsfm-colmap mapper: error: unrecognized argument --databse_path "
                   "(did you mean --database_path?)\n")
    assert not (tmp_path / "o").exists()


def test_flag_prefixes_are_not_taken(synthetic_db, tmp_path, capsys):
    db, _ = synthetic_db
    rc = exit_code(["mapper", "--database_path", str(db), "--output", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "unrecognized argument --output (did you mean --output_path?)" in err
    assert not (tmp_path / "o").exists()
    parser = build_parser()
    subparsers = next(a for a in parser._actions if hasattr(a, "choices") and
                      isinstance(a.choices, dict))
    assert not parser.allow_abbrev
    assert all(not p.allow_abbrev for p in subparsers.choices.values())


def test_one_error_prefix_per_command(synthetic_db, tmp_path, capsys):
    db, _ = synthetic_db
    out = str(tmp_path / "o")
    cases = {
        "unknown flag": ["mapper", "--database_path", str(db), "--output_path", out, "--x", "1"],
        "missing flag": ["mapper", "--database_path", str(db)],
        "stray word": ["mapper", "--database_path", str(db), "--output_path", out, "extra"],
        "bad value": ["mapper", "--database_path", str(db), "--output_path", out, "--seed", "x"],
        "bad boolean": ["mapper", "--database_path", str(db), "--output_path", out,
                        "--use_efns", "maybe"],
        "user error": ["mapper", "--database_path", str(tmp_path / "no.db"), "--output_path",
                       out],
    }
    for case, argv in cases.items():
        assert exit_code(argv) == 2, case
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("gpsfm-colmap mapper: error: "), \
            (case, lines)
    assert exit_code(["inspect", "--database_path", str(db), "extra"]) == 2
    assert capsys.readouterr().err.startswith("gpsfm-colmap inspect: error: unrecognized")


# -- output into a closed pipe --------------------------------------------------------------------
def test_inspect_into_a_closed_pipe(base):
    """`gpsfm-colmap inspect ... | head -1`: the reader went away; no traceback, exit 0."""
    p = subprocess.Popen([sys.executable, "-m", "gpsfm_colmap", "inspect", "--database_path",
                          str(base)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert p.stdout is not None and p.stderr is not None
    p.stdout.close()  # before the child prints anything
    err = p.stderr.read().decode()
    p.wait(timeout=60)
    assert p.returncode == 0, err
    assert "Traceback" not in err and "internal error" not in err, err
