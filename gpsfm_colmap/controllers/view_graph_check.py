"""``gpsfm-colmap view_graph_check``: find verified pairs that are wrong but self-consistent.

Reads a COLMAP database (read-only), runs the view-graph cleaning stage
(:mod:`gpsfm_colmap.processors.view_graph_cleaning`) on its usable verified pairs and, when an
output path is given, writes a COPY of the database without the suspect pairs' rows in
``two_view_geometries`` (the raw ``matches`` stay: COLMAP's mappers, incremental and global, only
use the verified geometries).  The input database is never written.
"""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path

from ..errors import UserError
from ..io.database import ReadOptions, check_lock_timeout, copy_database, read_database
from ..log import logger
from ..processors.view_graph_cleaning import (
    ViewGraphCleaningOptions,
    ViewGraphCleaningResult,
    clean_view_graph,
)
from ..scene.image_pair import pair_id_from_image_ids


def _check_output(database_path: Path, output_path: Path) -> None:
    try:
        same = output_path.resolve() == database_path.resolve() or (
            output_path.exists() and os.path.samefile(output_path, database_path))
    except OSError as e:
        raise UserError(f"Cannot use the output path {output_path}: {e.strerror}.") from None
    if same:
        raise UserError(f"The output database {output_path} is the input database: give another "
                        "path (the input is never changed).")
    if output_path.is_dir():
        raise UserError(f"The output database path {output_path} is a directory: give a file "
                        "path.")
    if not output_path.parent.is_dir():
        raise UserError(f"The folder of the output database {output_path} does not exist.")


def write_cleaned_copy(database_path: str | os.PathLike, output_path: str | os.PathLike,
                       removed: list[tuple[int, int]]) -> Path:
    """Copy the database to ``output_path`` and delete the ``removed`` pairs' verified
    geometries (``two_view_geometries`` rows) from the copy; returns the output path."""
    src, dst = Path(database_path), Path(output_path)
    tmp = dst.with_name(dst.name + ".tmp-view-graph-check")
    for side in (tmp, tmp.with_name(tmp.name + "-wal"), tmp.with_name(tmp.name + "-shm")):
        side.unlink(missing_ok=True)
    try:
        copy_database(src, tmp)
        con = sqlite3.connect(tmp, isolation_level=None)
        try:
            con.execute("BEGIN IMMEDIATE")
            # Both orders: a database with a reverse-order pair id is read as the same pair.
            ids = []
            for a, b in removed:
                ids.append((pair_id_from_image_ids(min(a, b), max(a, b)),))
                ids.append((int(max(a, b)) * 2147483647 + int(min(a, b)),))
            con.executemany("DELETE FROM two_view_geometries WHERE pair_id = ?", ids)
            con.execute("COMMIT")
            con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        finally:
            con.close()
        for side in ("-wal", "-shm"):
            p = tmp.with_name(tmp.name + side)
            if p.exists() and p.stat().st_size == 0:
                p.unlink()
        for side in ("-wal", "-shm"):       # no stale journal of an older file beside dst
            dst.with_name(dst.name + side).unlink(missing_ok=True)
        os.replace(tmp, dst)
        wal = tmp.with_name(tmp.name + "-wal")
        if wal.exists():
            os.replace(wal, dst.with_name(dst.name + "-wal"))
    except BaseException:
        for side in (tmp, tmp.with_name(tmp.name + "-wal"), tmp.with_name(tmp.name + "-shm")):
            side.unlink(missing_ok=True)
        raise
    return dst


def run_view_graph_check(database_path: str | os.PathLike,
                         output_database_path: str | os.PathLike | None = None,
                         options: ViewGraphCleaningOptions | None = None,
                         lock_timeout_s: float = 30.0) -> ViewGraphCleaningResult:
    """Find the suspect pairs of a database; with ``output_database_path``, write a copy of the
    database without them.  The input is only read.  Without ``options``: the defaults, on
    all cores."""
    timeout = check_lock_timeout(lock_timeout_s)
    src = Path(database_path)
    if output_database_path is not None:
        _check_output(src, Path(output_database_path))
    data = read_database(src, ReadOptions(lock_timeout_s=timeout))
    if not data.pairs:
        raise UserError(f"Database {data.path} has no usable verified pairs: run COLMAP's "
                        "feature matching first.")
    sizes = {i: (data.cameras[im.camera_id].width, data.cameras[im.camera_id].height)
             for i, im in data.images.items() if im.camera_id in data.cameras}
    result = clean_view_graph(data.pairs, data.keypoints, sizes,
                              options or ViewGraphCleaningOptions(num_threads=-1))
    result.image_names = {i: im.name for i, im in data.images.items()}
    if output_database_path is not None:
        removed = [(s.image_id1, s.image_id2) for s in result.suspects]
        write_cleaned_copy(src, output_database_path, removed)
        logger.info("wrote %s without %d suspect pair(s)", output_database_path, len(removed))
    return result
