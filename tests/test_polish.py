"""Issue #12: no seam for a COLMAP user (flags, errors, folders, scale, WAL files, Ctrl-C, API)."""

from __future__ import annotations

import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from gpsfm_colmap.cli import build_parser, main
from conftest import sha256


def _mapper_args(db: Path, out: Path, *extra: str) -> list[str]:
    return ["mapper", "--database_path", str(db), "--output_path", str(out), "--quiet", *extra]


def _exit_code(argv: list[str]) -> int:
    """``main(argv)``'s exit code, whether it returns it or argparse raises SystemExit."""
    try:
        return main(argv)
    except SystemExit as e:
        return int(e.code or 0)


def _listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


# -- 1. a missing matplotlib is found before anything runs ----------------------------------
def test_missing_matplotlib_fails_before_the_run(synthetic_db, tmp_path, monkeypatch, capsys):
    from gpsfm_colmap.controllers import mapper

    db, _ = synthetic_db
    for name in ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, name, None)  # any import of it raises ImportError

    def no_run(*args, **kwargs):
        raise AssertionError("the mapper ran although the report cannot be written")

    monkeypatch.setattr(mapper, "run_mapper", no_run)
    out, report = tmp_path / "sparse", tmp_path / "report"
    rc = main(_mapper_args(db, out, "--report_path", str(report)))
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "matplotlib" in lines[0] and "pip install" in lines[0], err
    assert not out.exists() and not report.exists()


# -- 2. boolean flags: the hint works as printed; COLMAP's 0/1 and a bare flag ---------------
def test_overwrite_hint_works_as_printed(synthetic_db, tmp_path, capsys):
    db, _ = synthetic_db
    out = tmp_path / "sparse"
    assert main(_mapper_args(db, out)) == 0
    capsys.readouterr()
    assert main(_mapper_args(db, out)) == 2
    err = capsys.readouterr().err
    hint = re.search(r"pass (--overwrite(?: [01])?)", err)
    assert hint, err
    assert _exit_code(_mapper_args(db, out, *hint.group(1).split())) == 0, \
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


# -- 3. no abbreviations, unknown flags named first, one prefix ------------------------------
def test_unknown_flag_is_named_first(synthetic_db, tmp_path, capsys):
    db, _ = synthetic_db
    rc = _exit_code(["mapper", "--databse_path", str(db), "--output_path", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2
    assert err == ("gpsfm-colmap mapper: error: unrecognized argument --databse_path "
                   "(did you mean --database_path?)\n")
    assert not (tmp_path / "o").exists()


def test_flag_prefixes_are_not_taken(synthetic_db, tmp_path, capsys):
    db, _ = synthetic_db
    rc = _exit_code(["mapper", "--database_path", str(db), "--output", str(tmp_path / "o")])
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
        assert _exit_code(argv) == 2, case
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("gpsfm-colmap mapper: error: "), \
            (case, lines)
    assert _exit_code(["inspect", "--database_path", str(db), "extra"]) == 2
    assert capsys.readouterr().err.startswith("gpsfm-colmap inspect: error: unrecognized")


# -- 4. model folders follow the umask, as COLMAP's do ---------------------------------------
@pytest.mark.parametrize("umask, mode", [(0o022, 0o755), (0o007, 0o770)])
def test_model_folders_follow_the_umask(tmp_path, umask, mode):
    from gpsfm_colmap.io.model_writer import write_models

    rec = pycolmap.Reconstruction()
    rec.add_camera(pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 100, 64, 48))
    old = os.umask(umask)
    try:
        out = tmp_path / "out"
        out.mkdir()
        write_models([rec], out)
    finally:
        os.umask(old)
    assert (out / "0").stat().st_mode & 0o777 == mode


# -- 5. models normalised as COLMAP's mappers normalise theirs -------------------------------
def _homography_residual(P: list[np.ndarray], M: list[np.ndarray]) -> float:
    """Smallest relative residual of P_i H = λ_i M_i over one 4x4 H and scales λ_i."""
    n = len(P)
    A = np.zeros((12 * n, 16 + n))
    for i, (p, m) in enumerate(zip(P, M)):
        A[12 * i:12 * i + 12, :16] = np.kron(p / np.linalg.norm(p), np.eye(4))
        A[12 * i:12 * i + 12, 16 + i] = -(m / np.linalg.norm(m)).ravel()
    s = np.linalg.svd(A, compute_uv=False)
    return float(s[-1] / s[0])


def test_models_are_normalised_like_colmaps(synthetic_db, tmp_path):
    from gpsfm_colmap.controllers.mapper import MapperOptions, reconstruct

    db, _ = synthetic_db
    out = tmp_path / "sparse"
    models = reconstruct(db, output_path=out, options=MapperOptions(write_projective=True))
    assert models
    for k, rec in models.items():
        written = pycolmap.Reconstruction(str(out / str(k)))
        for model in (rec, written):
            again = pycolmap.Reconstruction(model)
            sim = again.normalize()  # pycolmap's defaults: what COLMAP's mappers apply
            assert abs(sim.scale - 1.0) < 1e-6, sim
            assert np.linalg.norm(sim.translation) < 1e-6, sim
        centres = np.array([written.image(i).projection_center()
                            for i in written.reg_image_ids()])
        assert 5 < np.ptp(centres, axis=0).max() < 20
        # projective_cameras.txt still describes the model's images: one 4x4 homography
        # takes its cameras to the model's K [R | t]
        P, M = [], []
        for line in (out / str(k) / "projective_cameras.txt").read_text().splitlines():
            if line.startswith("#"):
                continue
            name, *values = line.split()
            P.append(np.array(values, dtype=float).reshape(3, 4))
            image = written.find_image_with_name(name)
            cam = written.camera(image.camera_id)
            M.append(cam.calibration_matrix() @ image.cam_from_world().matrix())
        assert len(P) == written.num_reg_images()
        assert _homography_residual(P, M) < 1e-2


# -- 6. reading a WAL database leaves its folder as it was -----------------------------------
def _checkpointed_wal_database(src: Path, dst: Path) -> Path:
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    con = sqlite3.connect(dst)
    assert con.execute("PRAGMA journal_mode=WAL").fetchone()[0] == "wal"
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.close()
    assert _listing(dst.parent) == [dst.name]  # no -wal, no -shm
    return dst


def test_reading_a_wal_database_leaves_no_files(synthetic_db, tmp_path, capsys):
    from gpsfm_colmap.io.database import read_database

    src, _ = synthetic_db
    db = _checkpointed_wal_database(src, tmp_path / "project" / "database.db")
    digest = sha256(db)
    assert len(read_database(db).images) == 8
    assert _listing(db.parent) == ["database.db"]
    assert main(["inspect", "--database_path", str(db)]) == 0
    assert main(_mapper_args(db, tmp_path / "sparse")) == 0
    capsys.readouterr()
    assert _listing(db.parent) == ["database.db"]
    assert sha256(db) == digest


def test_wal_of_another_connection_is_read_and_kept(synthetic_db, tmp_path):
    from gpsfm_colmap.io.database import read_database

    src, _ = synthetic_db
    db = _checkpointed_wal_database(src, tmp_path / "project" / "database.db")
    writer = sqlite3.connect(db, isolation_level=None)  # COLMAP, still running
    try:
        writer.execute("PRAGMA wal_autocheckpoint=0")
        writer.execute("UPDATE images SET name='renamed.png' WHERE image_id=1")
        wal = db.with_name("database.db-wal")
        assert wal.stat().st_size > 0
        data = read_database(db)
        assert data.images[1].name == "renamed.png"  # what is only in the -wal is read
        assert wal.stat().st_size > 0 and db.with_name("database.db-shm").exists()
    finally:
        writer.close()


def test_change_during_an_immutable_read_is_an_error(synthetic_db, tmp_path):
    from gpsfm_colmap.errors import DatabaseError
    from gpsfm_colmap.io.database import ReadOnlyDatabase

    src, _ = synthetic_db
    db = _checkpointed_wal_database(src, tmp_path / "project" / "database.db")
    with pytest.raises(DatabaseError, match="changed by another program while it was read"):
        with ReadOnlyDatabase(db) as rdb:
            rdb.conn.execute("SELECT COUNT(*) FROM images").fetchall()
            st = db.stat()
            os.utime(db, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a checkpoint wrote it
    assert _listing(db.parent) == ["database.db"]


# -- 7. Ctrl-C while the modules import: exit 130, no traceback ------------------------------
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
    r = _interrupt([sys.executable, "-c", _CONSOLE_SCRIPT, *_mapper_args(db, out)], delay,
                   ready=True)
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == 130, r.stderr
    assert "interrupted" in r.stderr, r.stderr
    assert not (out / "0").exists()


def test_ctrl_c_early_in_python_m(synthetic_db, tmp_path):
    db, _ = synthetic_db
    out = tmp_path / "sparse"
    r = _interrupt([sys.executable, "-m", "gpsfm_colmap", *_mapper_args(db, out)], 0.6,
                   ready=False)
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == 130, r.stderr
    assert not (out / "0").exists()


# -- 8. the self-calibration's log line ------------------------------------------------------
def test_self_calibration_log_names_every_camera():
    from gpsfm_colmap.estimators.self_calibration import _focal_text, _start_text

    assert _focal_text(np.array([1280.84])) == "focal length 1280.8 px (one camera)"
    text = _focal_text(np.array([1000.0, 1100.0, np.nan, 1200.0]))
    assert text == "focal length per camera (3 cameras): 1000.0, 1100.0, 1200.0 px"
    assert "10 cameras" in _focal_text(np.linspace(800, 1900, 10))
    assert _start_text("focal_grid:1339px") == "a focal-length guess of 1339 px"


# -- 10. dir() lists the public API ----------------------------------------------------------
def test_dir_lists_the_public_api():
    import gpsfm_colmap

    names = dir(gpsfm_colmap)
    assert set(gpsfm_colmap.__all__) <= set(names)
    assert "reconstruct" in names and "read_database" in names
