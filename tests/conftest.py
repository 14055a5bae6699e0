"""Shared fixtures: the shared data (``../shared/data`` beside the repository, or
``$GPSFM_SHARED_DATA``), synthetic pycolmap databases and edited copies of them.

The tests' other helper modules: synthetic.py (cameras, points, visibility, projections),
cli_outcomes.py (the command line run as a user runs it, and what it left behind)."""

from __future__ import annotations

import hashlib
import shutil
import sqlite3
from pathlib import Path

import pytest

from gpsfm_colmap.evaluation import shared_data

REPO = Path(__file__).resolve().parents[1]
STRECHA = ["fountain-P11", "Herz-Jesus-P8", "entry-P10"]
#: COLMAP's pair_id = image_id1 * MAXID + image_id2.
MAXID = 2147483647


#: The one path to the shared data; tests reach it through :func:`shared_path`.
DATA = shared_data(REPO)


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="session", autouse=True)
def shared_databases_stay_unwritten():
    """Every database of the shared data has the same bytes after the test session as
    before it: the mapper, the readers and every test only ever read the user's files (and
    pycolmap, which migrates a database it opens, only ever sees copies)."""
    before = {p: sha256(p) for p in sorted(DATA.rglob("*.db"))} if DATA.is_dir() else {}
    yield
    changed = [str(p) for p, h in before.items() if not p.exists() or sha256(p) != h]
    assert not changed, f"the test session changed shared databases: {changed}"


def shared_path(*parts: str) -> Path:
    """A path under the shared data folder, or skip the test with the reason."""
    p = DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared data not available: {p} is absent (CI lays ../shared beside the "
                    "clone; or set GPSFM_SHARED_DATA)")
    return p


def make_synthetic_database(path: Path, num_images: int = 8, num_points: int = 200, seed: int = 1,
                            **kw):
    """A COLMAP 4.x database made by pycolmap.synthesize_dataset; returns the true
    reconstruction."""
    import pycolmap

    pycolmap.set_random_seed(seed)
    opt = pycolmap.SyntheticDatasetOptions()
    opt.num_rigs = 1
    opt.num_cameras_per_rig = 1
    opt.num_frames_per_rig = num_images
    opt.num_points3D = num_points
    for k, v in kw.items():
        setattr(opt, k, v)
    db = pycolmap.Database.open(str(path))
    try:
        rec = pycolmap.synthesize_dataset(opt, db)
    finally:
        db.close()
    return rec


@pytest.fixture
def synthetic_db(tmp_path):
    path = tmp_path / "synthetic.db"
    rec = make_synthetic_database(path)
    return path, rec


def pid_of(i: int, j: int) -> int:
    """COLMAP's pair_id of images ``i``, ``j`` (in this order)."""
    return i * MAXID + j


def single_file(path: Path) -> Path:
    """Fold a WAL database into one rollback-journal file (so copies and hashes are whole)."""
    con = sqlite3.connect(path)
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.execute("PRAGMA journal_mode=DELETE")
    con.close()
    return path


def variant(base: Path, dst: Path, *sql: tuple) -> Path:
    """A copy of ``base`` with SQL statements ``(sql, params)`` or callables ``f(con)`` applied."""
    shutil.copyfile(base, dst)
    con = sqlite3.connect(dst)
    for s in sql:
        if callable(s):
            s(con)
        else:
            con.execute(*s) if isinstance(s, tuple) else con.execute(s)
    con.commit()
    con.close()
    return single_file(dst)


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """The demo database the cases edit (:func:`variant`): 8 images, 300 points, 1 px noise,
    10 % wrong matches, one file."""
    from gpsfm_colmap.controllers.demo import make_demo_database

    d = tmp_path_factory.mktemp("base")
    make_demo_database(d / "base.db", num_images=8, num_points=300, seed=1)
    return single_file(d / "base.db")
