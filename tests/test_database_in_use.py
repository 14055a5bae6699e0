"""A database COLMAP may still be using is read without disturbing it: a WAL database leaves
its folder as it was, another connection's WAL is read and kept, a change during the read is an
error, a lock is waited for (``--database_lock_timeout``) and then given up with a message."""

from __future__ import annotations

import os
import shutil
import sqlite3
import threading
import time
from pathlib import Path

import pytest

from gpsfm_colmap.cli import main
from cli_outcomes import assert_outcome, mapper_args, run_cli
from conftest import sha256


# -- reading a WAL database leaves its folder as it was -------------------------------------------
def _listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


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
    assert main(mapper_args(db, tmp_path / "sparse")) == 0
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


# -- locks ----------------------------------------------------------------------------------------
def _lock(path: Path) -> sqlite3.Connection:
    con = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    con.execute("BEGIN EXCLUSIVE")
    return con


def test_locked_database_gives_up_with_a_message(base, tmp_path):
    db = tmp_path / "locked.db"
    shutil.copyfile(base, db)
    sha = sha256(db)
    con = _lock(db)
    try:
        t0 = time.monotonic()
        r = run_cli("mapper", "--database_path", db, "--output_path", tmp_path / "out",
                    "--database_lock_timeout", "2", timeout=60)
        dt = time.monotonic() - t0
    finally:
        con.execute("ROLLBACK")
        con.close()
    assert_outcome(r.returncode, r.stderr, 2, r"stayed locked by another program for 2 s; wait "
                   r"until COLMAP has finished", db, sha, tmp_path / "out")
    assert "waiting for the database lock" in r.stderr
    assert 2.0 <= dt < 30, dt


def test_locked_database_is_read_once_released(base, tmp_path):
    db = tmp_path / "locked.db"
    shutil.copyfile(base, db)
    sha = sha256(db)
    con = _lock(db)
    timer = threading.Timer(2.5, lambda: (con.execute("ROLLBACK"), con.close()))
    timer.start()
    try:
        r = run_cli("mapper", "--database_path", db, "--output_path", tmp_path / "out",
                    "--database_lock_timeout", "30", timeout=90)
    finally:
        timer.join()
    models = assert_outcome(r.returncode, r.stderr, 0, r"waiting for the database lock.*"
                            r"lock released", db, sha, tmp_path / "out")
    assert models[0].num_reg_images() == 8
