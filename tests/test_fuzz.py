"""Fuzz the mapper with randomly damaged databases (seeded): never a traceback, never a hang.

Each case copies a small synthetic database (8 images), damages it at random with sqlite3 —
blobs truncated or with flipped bytes, NULL blobs, rows/cols swapped or wrong, wrong integer
columns (camera model, image size, config), rows deleted, now and then a damaged page of the
file itself — and runs ``gpsfm_colmap.cli.main`` in-process under a watchdog.  Every run must
end with exit code 0 or 2, no traceback and no internal error, the database's bytes unchanged
and complete models or none in the output folder.

``GPSFM_FUZZ_CASES=200 pytest tests/test_fuzz.py`` runs more cases (default 20, ≈ 15 s);
``GPSFM_FUZZ_SEED`` shifts the seeds.
"""

from __future__ import annotations

import os
import shutil
import signal
import sqlite3
from collections import Counter
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from gpsfm_colmap import cli
from gpsfm_colmap.controllers.demo import make_demo_database
from conftest import sha256

N_CASES = int(os.environ.get("GPSFM_FUZZ_CASES", "20"))
SEED0 = int(os.environ.get("GPSFM_FUZZ_SEED", "0"))
#: Seconds one mapper run may take before the watchdog fails the case (a normal run: < 2 s).
WATCHDOG_S = 60

# (table, key column, nullable blob columns, integer columns)
TABLES = {
    "keypoints": ("image_id", ["data"], ["rows", "cols"]),
    "two_view_geometries": ("pair_id", ["data", "F"], ["rows", "cols", "config"]),
    "cameras": ("camera_id", ["params"], ["model", "width", "height"]),
}


def _random_key(con: sqlite3.Connection, rng: np.random.Generator, table: str, key: str):
    keys = [r[0] for r in con.execute(f"SELECT {key} FROM {table}")]
    return keys[int(rng.integers(len(keys)))] if keys else None


def corrupt(con: sqlite3.Connection, rng: np.random.Generator) -> str:
    """Apply one random damage; returns what it did."""
    kind = rng.choice(["truncate", "flip", "null", "swap_rows_cols", "bad_int", "delete_row",
                       "shuffle_matches"], p=[0.2, 0.25, 0.1, 0.1, 0.15, 0.1, 0.1])
    table = str(rng.choice(list(TABLES)))
    key, blobs, ints = TABLES[table]
    k = _random_key(con, rng, table, key)
    if k is None:
        return "nothing (empty table)"
    if kind in ("truncate", "flip", "null"):
        col = str(rng.choice(blobs))
        (blob,) = con.execute(f"SELECT {col} FROM {table} WHERE {key}=?", (k,)).fetchone()
        if kind == "null" or blob is None:
            con.execute(f"UPDATE {table} SET {col}=NULL WHERE {key}=?", (k,))
            return f"NULL {table}.{col} of {k}"
        b = bytearray(blob)
        if kind == "truncate":
            b = b[: int(rng.integers(0, max(1, len(b))))]
        else:
            for _ in range(int(rng.integers(1, 9))):
                if b:
                    b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
        con.execute(f"UPDATE {table} SET {col}=? WHERE {key}=?", (bytes(b), k))
        return f"{kind} {table}.{col} of {k}"
    if kind == "swap_rows_cols":
        con.execute(f"UPDATE {table} SET rows=cols, cols=rows WHERE {key}=?",
                    (k,)) if table != "cameras" else \
            con.execute("UPDATE cameras SET width=height, height=width WHERE camera_id=?", (k,))
        return f"swap rows/cols of {table} {k}"
    if kind == "bad_int":
        col = str(rng.choice(ints))
        value = int(rng.choice([-1, 0, 1, 3, 7, 99, 2**31, int(rng.integers(-1000, 100000))]))
        con.execute(f"UPDATE {table} SET {col}=? WHERE {key}=?", (value, k))
        return f"{table}.{col} of {k} = {value}"
    if kind == "delete_row":
        table = str(rng.choice(["keypoints", "two_view_geometries", "images", "cameras"]))
        key = {"images": "image_id"}.get(table, TABLES.get(table, ("image_id",))[0])
        k = _random_key(con, rng, table, key)
        con.execute(f"DELETE FROM {table} WHERE {key}=?", (k,))
        return f"delete {table} {k}"
    # shuffle_matches: the inlier set of a pair re-paired at random (wrong but well-formed)
    k = _random_key(con, rng, "two_view_geometries", "pair_id")
    rows, cols, blob = con.execute("SELECT rows, cols, data FROM two_view_geometries "
                                   "WHERE pair_id=?", (k,)).fetchone()
    if blob is None or cols != 2 or len(blob) != rows * 8:
        return "nothing (pair already damaged)"
    m = np.frombuffer(blob, np.uint32).reshape(rows, 2).copy()
    m[:, 1] = rng.permutation(m[:, 1])
    con.execute("UPDATE two_view_geometries SET data=? WHERE pair_id=?", (m.tobytes(), k))
    return f"re-paired matches of pair {k}"


def damage_file(path: Path, rng: np.random.Generator) -> str:
    """Overwrite a few bytes of one page past the header (sqlite may call it malformed)."""
    b = bytearray(path.read_bytes())
    page = 4096
    if len(b) <= 2 * page:
        return "nothing (file too small)"
    start = int(rng.integers(1, len(b) // page)) * page + int(rng.integers(0, page - 64))
    b[start:start + 32] = rng.integers(0, 256, 32, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(b))
    return f"32 random bytes at offset {start}"


@pytest.fixture(scope="module")
def base_db(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("fuzzbase")
    path = d / "base.db"
    make_demo_database(path, num_images=8, num_points=200, seed=5)
    con = sqlite3.connect(path)
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.execute("PRAGMA journal_mode=DELETE")
    con.close()
    return path


class _Watchdog(Exception):
    pass


def _alarm(signum, frame):
    raise _Watchdog(f"a mapper run took more than {WATCHDOG_S} s")


def _check_models(out: Path) -> int:
    if not out.exists():
        return 0
    names = [p.name for p in out.iterdir()]
    assert not [n for n in names if n.startswith((".tmp-", ".old-"))], names
    k = 0
    while (out / str(k)).is_dir():
        rec = pycolmap.Reconstruction(str(out / str(k)))
        assert rec.num_reg_images() >= 3
        k += 1
    assert sorted(n for n in names if n.isdigit()) == sorted(str(i) for i in range(k)), names
    return k


def test_fuzz_never_a_traceback(base_db, tmp_path, capsys):
    outcomes = Counter()
    log = []
    old = signal.signal(signal.SIGALRM, _alarm)
    try:
        for case in range(N_CASES):
            seed = SEED0 + case
            rng = np.random.default_rng(seed)
            db = tmp_path / f"case{case}.db"
            shutil.copyfile(base_db, db)
            con = sqlite3.connect(db)
            what = [corrupt(con, rng) for _ in range(int(rng.integers(1, 4)))]
            con.commit()
            con.close()
            if rng.random() < 0.1:
                what.append(damage_file(db, rng))
            sha = sha256(db)
            out = tmp_path / f"out{case}"
            capsys.readouterr()
            signal.alarm(WATCHDOG_S)
            try:
                code = cli.main(["mapper", "--database_path", str(db), "--output_path", str(out),
                                 "--quiet"])
            finally:
                signal.alarm(0)
            err = capsys.readouterr().err
            ctx = f"case {case} (seed {seed}): {what}\n{err[-2000:]}"
            # 3: a model failed verification (e.g. a damaged camera made it wrong): not written
            assert code in (0, 2, 3), ctx
            assert "Traceback" not in err and "internal error" not in err, ctx
            assert sha256(db) == sha, ctx
            n_models = _check_models(out)
            if code == 3:
                assert "failed verification" in err, ctx
            else:
                assert (n_models > 0) == (code == 0), ctx
            outcomes[code] += 1
            log.append(f"case {case}: exit {code}, {n_models} model(s): {'; '.join(what)}")
            shutil.rmtree(out, ignore_errors=True)
            db.unlink()
    finally:
        signal.signal(signal.SIGALRM, old)
    with capsys.disabled():
        if os.environ.get("GPSFM_FUZZ_VERBOSE"):
            print("\n" + "\n".join(log))
    assert sum(outcomes.values()) == N_CASES
    # damage is mostly local: most cases must still give a model (the test can fail)
    assert outcomes[0] >= N_CASES // 2, (outcomes, log)
