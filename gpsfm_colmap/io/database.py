"""Read a COLMAP database, read-only.

The user's database is opened with SQLite's read-only URI (``mode=ro``) and never through
``pycolmap.Database.open``, which migrates old files in place.  Its bytes are identical after any
run.  COLMAP 3.x (no rig tables) and 4.x (``rigs``, ``frames``, ...) schemas are both read: the
tables this package needs (cameras, images, keypoints, two_view_geometries) have the same columns
in both.

Conventions (COLMAP's):

* ``pair_id = image_id1 * 2147483647 + image_id2`` with ``image_id1 < image_id2``;
* keypoints: float32 blob of ``rows x cols`` (cols 2, 4 or 6), x and y first, pixel coordinates;
* inlier matches: uint32 blob ``(rows, 2)`` — keypoint index in image_id1, in image_id2;
* F: float64 3x3 row-major with ``x2^T F x1 = 0`` for the pair (image_id1, image_id2).
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DatabaseError, UserError
from ..log import logger
from ..scene.image_pair import Pair, image_ids_from_pair_id
from ..scene.image_pair import pair_id_from_image_ids as pair_id_from_image_ids  # re-exported

#: two_view_geometries.config values (COLMAP's TwoViewGeometry::ConfigurationType).
CONFIG_NAMES: dict[int, str] = {
    0: "undefined",
    1: "degenerate",
    2: "calibrated",
    3: "uncalibrated",
    4: "planar",
    5: "panoramic",
    6: "planar_or_panoramic",
    7: "watermark",
    8: "multiple",
}

REQUIRED_TABLES = ("cameras", "images", "keypoints", "two_view_geometries")


@dataclass(frozen=True)
class Camera:
    """One row of the ``cameras`` table."""

    camera_id: int
    model: str  #: COLMAP model name, e.g. ``"SIMPLE_RADIAL"``; ``"UNKNOWN_<id>"`` if unknown
    width: int
    height: int
    params: np.ndarray  #: (p,) float64, COLMAP's parameter order for the model
    has_prior_focal_length: bool

    @property
    def model_known(self) -> bool:
        return not self.model.startswith("UNKNOWN")


@dataclass(frozen=True)
class Image:
    """One row of the ``images`` table."""

    image_id: int
    name: str
    camera_id: int


@dataclass
class ReadOptions:
    """Which verified pairs may serve the mapper."""

    #: Pairs with fewer inlier matches are excluded (COLMAP's two-view min_num_inliers is 15).
    min_num_inliers: int = 15
    #: Configurations that carry no usable epipolar geometry.  Panoramic (5) pairs have no
    #: baseline, so their F is meaningless; planar (4) and planar-or-panoramic (6) pairs are kept
    #: (their F is ill-conditioned but usually right, and EFNS re-estimates it).
    exclude_configs: tuple[int, ...] = (0, 1, 5, 7)
    #: Seconds to wait for a database locked by a writer (COLMAP still running) before giving
    #: up with a clear message.
    lock_timeout_s: float = 30.0
    # The geometric check (matches that disagree with their own F) is not the reader's:
    # gpsfm_colmap.processors.pair_filter (PairFilterOptions).


#: The longest wait for a locked database that an option may ask for (one day).
MAX_LOCK_TIMEOUT_S = 86400.0


def check_lock_timeout(timeout_s: float) -> float:
    """``timeout_s`` (seconds) as a float; :class:`UserError` unless 0 <= it <= 86400."""
    try:
        t = float(timeout_s)
    except (TypeError, ValueError):
        t = float("nan")
    if not (0.0 <= t <= MAX_LOCK_TIMEOUT_S):
        raise UserError("Invalid option: database_lock_timeout must be between 0 and "
                        f"{MAX_LOCK_TIMEOUT_S:g} s.")
    return t


@dataclass
class DatabaseData:
    """What the mapper needs from a COLMAP database, as plain numpy data."""

    path: Path
    schema: str  #: "3.x" (no rig tables) or "4.x"
    cameras: dict[int, Camera]
    images: dict[int, Image]
    keypoints: dict[int, np.ndarray]  #: image_id -> (N, 2) float64 pixel coordinates
    pairs: list[Pair]  #: the usable verified pairs, sorted by pair_id
    num_verified_pairs: int  #: rows of two_view_geometries with at least one inlier
    config_counts: Counter = field(default_factory=Counter)  #: config name -> verified pairs
    excluded: Counter = field(default_factory=Counter)  #: reason -> excluded pairs
    problems: Counter = field(default_factory=Counter)  #: damaged content that was skipped

    @property
    def usable_pairs(self) -> list[Pair]:
        return self.pairs


def _camera_model_name(model_id: int) -> str:
    import pycolmap

    known = {int(v.value): n for n, v in pycolmap.CameraModelId.__members__.items()
             if n != "INVALID"}
    try:
        return known.get(int(model_id), f"UNKNOWN_{model_id}")
    except (ValueError, TypeError, OverflowError):
        return f"UNKNOWN_{model_id}"


def check_database_path(path: str | os.PathLike) -> Path:
    """Raise :class:`UserError` unless ``path`` is a non-empty file that starts like SQLite."""
    p = Path(path)
    try:
        exists, is_dir = p.exists(), p.is_dir()
    except OSError as e:  # e.g. a name too long: pathlib's exists() raises
        raise UserError(f"Cannot use the database path {p}: {e.strerror}.") from None
    if not exists:
        raise UserError(f"Database not found: {p} does not exist.")
    if is_dir:
        raise UserError(f"Database path {p} is a directory, not a COLMAP database file.")
    if not p.is_file():  # a FIFO would block the read below; a device is no database
        raise UserError(f"Database path {p} is not a regular file, so not a COLMAP database.")
    try:
        with open(p, "rb") as f:
            header = f.read(100)
    except OSError as e:
        raise UserError(f"Cannot read the database {p}: {e.strerror}.") from None
    if len(header) == 0:
        raise DatabaseError(f"Database {p} is empty (0 bytes): it is not a COLMAP database.")
    if not header.startswith(b"SQLite format 3\x00"):
        raise DatabaseError(f"{p} is not an SQLite file, so it is not a COLMAP database.")
    if len(header) < 100:
        raise DatabaseError(f"Database {p} is truncated (only {len(header)} bytes).")
    return p


class ReadOnlyDatabase:
    """A read-only SQLite connection to a COLMAP database (a context manager).

    Opens ``file:PATH?mode=ro``.  If SQLite cannot open it read-only in place (a WAL database in
    a folder the user cannot write, where SQLite needs the ``-shm`` file), the database and its
    ``-wal`` are copied to a temporary folder and the copy is read; the user's files are never
    opened for writing either way.

    The folder is left as it was found.  A WAL-mode database (COLMAP's) with no ``-wal`` file is
    opened with ``immutable=1``: a ``mode=ro`` open would create ``-wal`` and ``-shm`` files
    beside it that a read-only connection cannot remove on closing.  No ``-wal`` means no
    connection has the database open (SQLite keeps one while it has) and the file alone holds
    everything; a writer that starts meanwhile is not locked out, so the file is checked on the
    way out and a change during the read is an error (:meth:`changed`).  With a ``-wal`` (a
    program has it open, or left data in it) the ordinary ``mode=ro`` open reads the ``-wal``
    too; those files were there already, and nothing is ever deleted.
    """

    def __init__(self, path: str | os.PathLike, timeout_s: float = 30.0) -> None:
        self.path = check_database_path(path)
        self.timeout_s = timeout_s
        self._tmpdir: str | None = None
        self._immutable_state: tuple | None = None  # the file's stat when read with immutable=1
        self.conn: sqlite3.Connection | None = None
        self.conn = self._connect()

    def _open(self, p: Path, timeout_s: float = 0.0, immutable: bool = False
              ) -> sqlite3.Connection:
        flags = "mode=ro&immutable=1" if immutable else "mode=ro"
        conn = sqlite3.connect(f"{p.resolve().as_uri()}?{flags}", uri=True, timeout=timeout_s,
                               isolation_level=None)
        try:
            # One read transaction for the whole read: a consistent snapshot, and a writer
            # cannot commit half-way through it (rollback-journal mode).
            conn.execute("BEGIN")
            conn.execute("SELECT name FROM sqlite_master LIMIT 1").fetchall()
        except BaseException:
            conn.close()
            raise
        return conn

    def _open_waiting(self, p: Path) -> sqlite3.Connection:
        """Open ``p``; while a writer holds the lock, wait (saying so) up to ``timeout_s``."""
        deadline = time.monotonic() + max(0.0, self.timeout_s)
        waited = False
        while True:
            try:
                conn = self._open(p)
                if waited:
                    logger.info("database lock released; reading %s", self.path)
                return conn
            except sqlite3.OperationalError as e:
                msg = str(e).lower()
                if "locked" not in msg and "busy" not in msg:
                    raise
                if time.monotonic() >= deadline:
                    raise DatabaseError(
                        f"Database {self.path} stayed locked by another program for "
                        f"{self.timeout_s:g} s; wait until COLMAP has finished writing it "
                        "(or raise --database_lock_timeout)."
                    ) from None
                if not waited:
                    logger.warning("waiting for the database lock: another program is writing "
                                   "%s (up to %g s)", self.path, self.timeout_s)
                    waited = True
                time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))

    def _connect(self) -> sqlite3.Connection:
        if _is_wal_mode(self.path) and not _sidecar(self.path, "-wal").exists():
            state = _file_state(self.path)
            try:
                conn = self._open(self.path, immutable=True)
                self._immutable_state = state
                return conn
            except sqlite3.DatabaseError as e:  # the ordinary open reports it
                logger.debug("immutable open of %s failed (%s)", self.path, e)
        try:
            return self._open_waiting(self.path)
        except sqlite3.DatabaseError as e:
            msg = str(e).lower()
            if "not a database" in msg or "malformed" in msg:
                raise DatabaseError(
                    f"Database {self.path} is damaged or truncated ({e}); it cannot be read."
                ) from None
            logger.debug("read-only open of %s failed (%s); reading a temporary copy", self.path, e)
        self._tmpdir = tempfile.mkdtemp(prefix="gpsfm_db_")
        copy = Path(self._tmpdir) / self.path.name
        try:
            copy_database(self.path, copy)
            return self._open_waiting(copy)
        except sqlite3.DatabaseError as e:
            self.close()
            raise DatabaseError(f"Database {self.path} cannot be read: {e}.") from None
        except OSError as e:
            self.close()
            raise DatabaseError(f"Database {self.path} cannot be read: {e.strerror}.") from None
        except BaseException:
            self.close()
            raise

    def tables(self) -> set[str]:
        rows = self.conn.execute("SELECT name FROM sqlite_master WHERE type='table'").fetchall()
        return {r[0] for r in rows}

    def close(self) -> None:
        conn = getattr(self, "conn", None)
        if conn is not None:
            conn.close()
            self.conn = None  # type: ignore[assignment]
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None

    def changed(self) -> bool:
        """True when a file read with ``immutable=1`` is no longer the file that was opened (a
        program wrote it meanwhile: what was read may mix two states)."""
        return self._immutable_state is not None and _file_state(self.path) != self._immutable_state

    def __enter__(self) -> "ReadOnlyDatabase":
        return self

    def __exit__(self, exc_type: type | None, *exc: object) -> None:
        changed = self.changed()
        self.close()
        if changed and (exc_type is None or issubclass(exc_type, Exception)):
            raise DatabaseError(
                f"Database {self.path} was changed by another program while it was read; run "
                "again when COLMAP has finished writing it.") from None


def _sidecar(path: Path, suffix: str) -> Path:
    """``DB-wal``, ``DB-shm`` or ``DB-journal`` beside the database file ``DB``."""
    return path.with_name(path.name + suffix)


def _is_wal_mode(path: Path) -> bool:
    """The database file's header says WAL mode (read and write versions 2, bytes 18-19)."""
    try:
        with open(path, "rb") as f:
            header = f.read(20)
    except OSError:
        return False
    return len(header) == 20 and header[18] == 2 and header[19] == 2


def _file_state(path: Path) -> tuple:
    try:
        st = os.stat(path)
    except OSError:
        return ()
    return (st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def _blob_array(blob: object, dtype: type, rows: int, cols: int) -> np.ndarray | None:
    """The blob as a (rows, cols) array, or None if it is missing or of the wrong size."""
    if not isinstance(blob, (bytes, bytearray, memoryview)) or rows < 0 or cols <= 0:
        return None
    itemsize = np.dtype(dtype).itemsize
    if len(blob) != rows * cols * itemsize:
        return None
    return np.frombuffer(blob, dtype=dtype).reshape(rows, cols)


def _read_F(blob: object) -> np.ndarray | None:
    if not isinstance(blob, (bytes, bytearray, memoryview)) or len(blob) != 72:
        return None
    return np.frombuffer(blob, dtype=np.float64).reshape(3, 3).copy()


def _as_int(value: object) -> int:
    """An integer column value; ValueError for NULL, text or a non-integral number."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"not an integer: {value!r}")
    if isinstance(value, float) and not value.is_integer():
        raise ValueError(f"not an integer: {value!r}")
    return int(value)


def _checked_camera(
    camera_id: int, model: object, width: object, height: object, params: object, prior: object,
    problems: Counter,
) -> Camera | None:
    """A camera row as a :class:`Camera`; a guessed SIMPLE_RADIAL where its model or params are
    unusable; None (counted) where even its image size is unusable."""
    import pycolmap

    try:
        w, h = _as_int(width), _as_int(height)
    except ValueError:
        w = h = 0
    if not (0 < w < 1_000_000 and 0 < h < 1_000_000):
        problems["camera with an invalid image size (its images are left out)"] += 1
        logger.warning("camera %d has an invalid image size (%r x %r); its images are left out",
                       camera_id, width, height)
        return None
    try:
        model_id = _as_int(model)
    except ValueError:
        model_id = -1
    name = _camera_model_name(model_id) if model_id >= 0 else f"UNKNOWN_{model!r}"
    p = None
    if isinstance(params, (bytes, bytearray, memoryview)) and len(params) % 8 == 0:
        p = np.frombuffer(params, dtype=np.float64).copy()
    reason = None
    if name.startswith("UNKNOWN"):
        reason = f"unknown camera model id {model!r}"
        problems["camera with unknown model"] += 1
    else:
        expected = len(pycolmap.Camera.create_from_model_name(1, name, 1.0, w, h).params)
        if p is None or p.size != expected or not np.all(np.isfinite(p)) or \
                np.any(np.abs(p) > 1e8):
            reason = f"{name} parameters are damaged"
            problems["camera with damaged parameters"] += 1
        else:
            c = pycolmap.Camera.create_from_model_name(1, name, 1.0, w, h)
            c.params = p
            pp = [c.params[k] for k in c.principal_point_idxs()]
            if any(c.params[k] <= 0 for k in c.focal_length_idxs()) or \
                    c.has_bogus_params(0.05, 20.0, 1.0) or \
                    (len(pp) == 2 and not (0 <= pp[0] <= w and 0 <= pp[1] <= h)):
                # COLMAP's own bogus test (focal 0.05-20 x image size, |distortion| <= 1) and a
                # principal point inside the image
                reason = f"{name} parameters are implausible ({', '.join(f'{v:g}' for v in p)})"
                problems["camera with damaged parameters"] += 1
    if reason is None:
        return Camera(camera_id, name, w, h, p, bool(prior))
    focal = 1.2 * max(w, h)
    model = "SIMPLE_RADIAL" if name.startswith("UNKNOWN") else name
    guess = pycolmap.Camera.create_from_model_name(camera_id, model, focal, w, h)
    logger.warning("camera %d: %s; using %s with default parameters and a guessed focal of "
                   "%g px instead (self-calibration estimates it)", camera_id, reason, model,
                   focal)
    return Camera(camera_id, model, w, h, np.asarray(guess.params, np.float64), False)


def read_database(
    path: str | os.PathLike, options: ReadOptions | None = None, timeout_s: float | None = None
) -> DatabaseData:
    """Read cameras, images, keypoints and the usable verified pairs of a COLMAP database.

    Read-only: the file's bytes are never changed.  Pairs that cannot serve are excluded and
    counted by reason in ``DatabaseData.excluded``; damaged content (blobs of the wrong size,
    match indices out of range, unknown camera models) is skipped and counted in
    ``DatabaseData.problems``.

    Raises:
        UserError: the path is missing, a directory, not SQLite, damaged, or not a COLMAP
            database.
    """
    options = options or ReadOptions()
    if timeout_s is None:
        timeout_s = options.lock_timeout_s
    t0 = time.perf_counter()
    with ReadOnlyDatabase(path, timeout_s=timeout_s) as db:
        tables = db.tables()
        missing = [t for t in REQUIRED_TABLES if t not in tables]
        if missing:
            raise DatabaseError(
                f"{db.path} is an SQLite file but not a COLMAP database "
                f"(no table {', '.join(missing)})."
            )
        schema = "4.x" if {"rigs", "frames"} & tables else "3.x"
        try:
            data = _read_tables(db.conn, db.path, schema, options)
        except sqlite3.DatabaseError as e:
            raise DatabaseError(f"Database {db.path} cannot be read: {e}.") from None
    logger.debug("read %s in %.3f s", path, time.perf_counter() - t0)
    if data.problems:
        logger.warning("damaged content skipped in %s: %s", db.path, ", ".join(
            f"{k}: {v}" for k, v in sorted(data.problems.items(), key=lambda kv: -kv[1])))
    if data.excluded:
        logger.info("verified pairs left out: %s", ", ".join(
            f"{k}: {v}" for k, v in sorted(data.excluded.items(), key=lambda kv: -kv[1])))
    no_kp = sorted(set(data.images) - set(data.keypoints))
    if no_kp and data.keypoints:
        names = ", ".join(data.images[i].name for i in no_kp[:10])
        more = f" (+{len(no_kp) - 10} more)" if len(no_kp) > 10 else ""
        logger.warning("%d image(s) without usable keypoints are left out: %s%s", len(no_kp),
                       names, more)
    return data


def _read_cameras(conn: sqlite3.Connection, problems: Counter) -> dict[int, Camera]:
    """camera_id → :class:`Camera` of the ``cameras`` table (see :func:`_checked_camera`)."""
    cameras: dict[int, Camera] = {}
    for row in conn.execute(
        "SELECT camera_id, model, width, height, params, prior_focal_length FROM cameras"
    ):
        try:
            camera_id = _as_int(row[0])
        except ValueError:
            problems["unreadable camera row"] += 1
            continue
        cam = _checked_camera(camera_id, *row[1:], problems=problems)
        if cam is not None:
            cameras[camera_id] = cam
    return cameras


def _read_images(conn: sqlite3.Connection, cameras: dict[int, Camera],
                 problems: Counter) -> dict[int, Image]:
    """image_id → :class:`Image` of the ``images`` table whose camera is in ``cameras``."""
    images: dict[int, Image] = {}
    for image_id, name, camera_id in conn.execute("SELECT image_id, name, camera_id FROM images"):
        try:
            image_id, camera_id = _as_int(image_id), _as_int(camera_id)
        except ValueError:
            problems["unreadable image row"] += 1
            continue
        if camera_id not in cameras:
            problems["image whose camera is missing"] += 1
            continue
        if not isinstance(name, str) or not name:
            name = f"image_{image_id}"
            problems["image without a name"] += 1
        images[image_id] = Image(image_id, name, camera_id)
    return images


def _read_keypoints(conn: sqlite3.Connection, cameras: dict[int, Camera],
                    images: dict[int, Image], problems: Counter) -> dict[int, np.ndarray]:
    """image_id → (n_kp, 2) float64 keypoint x, y in pixels of the ``keypoints`` table.

    Only images in ``images`` with a keypoint; keypoints far outside the image (or not finite)
    are damaged: NaN, never matched.
    """
    keypoints: dict[int, np.ndarray] = {}
    for image_id, rows, cols, blob in conn.execute(
        "SELECT image_id, rows, cols, data FROM keypoints"
    ):
        try:
            image_id, rows, cols = _as_int(image_id), _as_int(rows), _as_int(cols)
        except ValueError:
            problems["unreadable keypoint row"] += 1
            continue
        if image_id not in images:
            continue
        if rows == 0:
            continue
        arr = _blob_array(blob, np.float32, rows, cols)
        if arr is None or cols < 2:
            problems["keypoint blob of the wrong size"] += 1
            continue
        xy = arr[:, :2].astype(np.float64)
        # Keypoints far outside the image (or not finite) are damaged: NaN, never matched.
        cam = cameras[images[image_id].camera_id]
        bad = ~np.isfinite(xy).all(axis=1)
        with np.errstate(invalid="ignore"):
            bad |= (np.abs(xy[:, 0] - cam.width / 2) > cam.width) | \
                (np.abs(xy[:, 1] - cam.height / 2) > cam.height)
        if bad.any():
            problems["damaged keypoints (not finite or far outside the image)"] += int(bad.sum())
            xy[bad] = np.nan
        keypoints[image_id] = xy
    return keypoints


def _usable_matches(matches: np.ndarray, kp1: np.ndarray, kp2: np.ndarray,
                    problems: Counter) -> np.ndarray:
    """The (k, 2) inlier matches without indices out of range of ``kp1`` (n1, 2), ``kp2``
    (n2, 2) and without matches to a damaged (NaN) keypoint, each dropped one counted."""
    valid = (matches[:, 0] < kp1.shape[0]) & (matches[:, 1] < kp2.shape[0])
    if not valid.all():
        problems["match index out of range"] += int((~valid).sum())
        matches = matches[valid]
    finite = np.isfinite(kp1[matches[:, 0]]).all(axis=1) & \
        np.isfinite(kp2[matches[:, 1]]).all(axis=1)
    if not finite.all():
        problems["match to a damaged keypoint"] += int((~finite).sum())
        matches = matches[finite]
    return matches


def _unusable_F(F: np.ndarray | None, F_blob: object) -> str | None:
    """Why the pair's 3×3 ``F`` cannot serve (missing, damaged, non-finite, rank < 2), or None."""
    if F is None:
        return "missing F" if F_blob is None else "damaged F"
    if not np.all(np.isfinite(F)):
        return "non-finite F"
    norm = float(np.linalg.norm(F))
    if not (np.isfinite(norm) and norm > 0.0):
        return "rank-deficient F"
    s = np.linalg.svd(F / norm, compute_uv=False)
    if s[1] < 1e-12 * s[0]:
        return "rank-deficient F"
    return None


def _checked_pair(id1: int, id2: int, rows: int, cols: int, blob: object, config: int,
                  F_blob: object, images: dict[int, Image], keypoints: dict[int, np.ndarray],
                  seen: set[tuple[int, int]], options: ReadOptions, excluded: Counter,
                  problems: Counter) -> Pair | None:
    """One verified two_view_geometries row as a :class:`Pair` (image_id1 < image_id2, its
    ``seen`` entry added), or None with the reason counted in ``excluded`` / ``problems``."""
    if id1 == id2:
        excluded["pair of an image with itself"] += 1
        return None
    if id1 not in images or id2 not in images:
        excluded["image not in the database"] += 1
        return None
    if config in options.exclude_configs or config not in CONFIG_NAMES:
        excluded[f"config {CONFIG_NAMES.get(config, config)}"] += 1
        return None
    matches = _blob_array(blob, np.uint32, rows, cols)
    if matches is None or cols != 2:
        problems["match blob of the wrong size"] += 1
        excluded["damaged inlier matches"] += 1
        return None
    F = _read_F(F_blob)
    reverse = id1 > id2
    if reverse:
        # A pair_id computed as id2 * M + id1: the same pair seen from the other image.
        problems["pair stored in reverse order (image_id1 > image_id2)"] += 1
        id1, id2 = id2, id1
        matches = matches[:, ::-1]
        F = F.T.copy() if F is not None else None
    if (id1, id2) in seen:
        excluded["duplicate pair"] += 1
        return None
    kp1, kp2 = keypoints.get(id1), keypoints.get(id2)
    if kp1 is None or kp2 is None:
        excluded["image without keypoints"] += 1
        return None
    matches = _usable_matches(matches, kp1, kp2, problems)
    reason = _unusable_F(F, F_blob)
    if reason is not None:
        excluded[reason] += 1
        return None
    if matches.shape[0] < options.min_num_inliers:
        excluded[f"fewer than {options.min_num_inliers} inliers"] += 1
        return None
    seen.add((id1, id2))
    return Pair(id1, id2, config, F, np.ascontiguousarray(matches))


def _read_pairs(conn: sqlite3.Connection, images: dict[int, Image],
                keypoints: dict[int, np.ndarray], options: ReadOptions, problems: Counter):
    """The usable verified pairs of the ``two_view_geometries`` table, by pair_id.

    Returns ``(pairs, num_verified, config_counts, excluded)``: the rows with inliers are
    verified and counted by configuration; ``excluded`` counts the left-out ones by reason.
    """
    pairs: list[Pair] = []
    seen: set[tuple[int, int]] = set()
    excluded: Counter = Counter()
    config_counts: Counter = Counter()
    num_verified = 0
    for pid, rows, cols, blob, config, F_blob in conn.execute(
        "SELECT pair_id, rows, cols, data, config, F FROM two_view_geometries ORDER BY pair_id"
    ):
        try:
            pid, rows, cols = _as_int(pid), _as_int(rows), _as_int(cols)
            id1, id2 = image_ids_from_pair_id(pid)
        except (ValueError, TypeError, OverflowError):
            problems["unreadable two_view_geometries row"] += 1
            continue
        if rows == 0:
            continue
        num_verified += 1
        try:
            config = _as_int(config)
        except ValueError:
            config = 0
        config_counts[CONFIG_NAMES.get(config, f"config {config}")] += 1
        pair = _checked_pair(id1, id2, rows, cols, blob, config, F_blob, images, keypoints,
                             seen, options, excluded, problems)
        if pair is not None:
            pairs.append(pair)
    pairs.sort(key=lambda p: p.pair_id)
    return pairs, num_verified, config_counts, excluded


def _read_tables(
    conn: sqlite3.Connection, path: Path, schema: str, options: ReadOptions
) -> DatabaseData:
    """The cameras, images, keypoints and usable verified pairs of an open database."""
    problems: Counter = Counter()
    cameras = _read_cameras(conn, problems)
    images = _read_images(conn, cameras, problems)
    keypoints = _read_keypoints(conn, cameras, images, problems)
    pairs, num_verified, config_counts, excluded = _read_pairs(conn, images, keypoints, options,
                                                               problems)
    return DatabaseData(
        path=path,
        schema=schema,
        cameras=cameras,
        images=images,
        keypoints=keypoints,
        pairs=pairs,
        num_verified_pairs=num_verified,
        config_counts=config_counts,
        excluded=excluded,
        problems=problems,
    )


def copy_database(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Copy a COLMAP database file and its ``-wal`` journal (when there is one) to ``dst``.

    Only reads ``src``: the copy is what pycolmap (which opens databases read-write) or a
    corrupting experiment may touch.  Returns ``dst`` as a Path.
    """
    src, dst = Path(src), Path(dst)
    shutil.copyfile(src, dst)
    wal = src.with_name(src.name + "-wal")
    if wal.exists():
        shutil.copyfile(wal, dst.with_name(dst.name + "-wal"))
    return dst


#: Tables the private copy gets from what the reader holds, never from the user's file: their
#: blobs are the bulk of a database (128 bytes of descriptor a keypoint, every pair's raw
#: matches — about 1 GB at 1000 images of 8k SIFT features).
_REBUILT_TABLES = ("keypoints", "descriptors", "matches", "two_view_geometries")


def write_sanitized_copy(data: DatabaseData, dst: str | os.PathLike) -> Path:
    """A new database at ``dst`` (a TEMPORARY path) holding only what the reader accepted.

    pycolmap (track completion and absolute pose in the metric stage) reads the database with
    COLMAP's C++ code, which does not survive every kind of damaged content the reader skips.
    The copy has the user's tables and indices (3.x or 4.x schema, created from its
    ``sqlite_master``; no triggers or views) and the rows of its small tables (cameras, images,
    rigs, frames, ...), with the cameras as read (unknown models replaced) and only the images
    with a usable camera; its keypoints are the reader's (damaged ones NaN, never matched), its
    verified pairs exactly the usable ones with their cleaned inlier matches (reverse-order
    pair ids put right), and it has no descriptors and no raw matches — nothing of those is
    read or copied.  A schema this cannot rebuild (virtual tables, generated columns, ...)
    falls back to a copy of the whole file, emptied the same way.  Image ids, names and
    keypoint counts are unchanged, so the copy fits the reconstruction.  The user's file is
    only read.
    """
    import pycolmap

    dst = Path(dst)
    try:
        _rebuild(data, dst, pycolmap)
    except sqlite3.Error as e:
        logger.debug("private database: rebuilding failed (%s); copying the whole file", e)
        for p in (dst, _sidecar(dst, "-wal"), _sidecar(dst, "-shm"), _sidecar(dst, "-journal")):
            p.unlink(missing_ok=True)
        copy_database(data.path, dst)
        _edit(dst, lambda con, tables: (
            [con.execute(f"DELETE FROM {_q(t)}") for t in _REBUILT_TABLES if t in tables],
            _sanitize(con, data, tables, pycolmap)))
    return dst


def _q(name: str) -> str:
    """An SQL identifier, quoted."""
    return '"' + name.replace('"', '""') + '"'


def _edit(path: Path, change) -> None:
    """``change(connection, table names)`` in one transaction on the database at ``path``."""
    con = sqlite3.connect(path, isolation_level=None)
    try:
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        con.execute("BEGIN IMMEDIATE")
        change(con, tables)
        con.execute("COMMIT")
    except BaseException:
        if con.in_transaction:
            con.execute("ROLLBACK")
        raise
    finally:
        con.close()


def _rebuild(data: DatabaseData, dst: Path, pycolmap) -> None:
    """The new private database from the user's schema and small tables (see
    :func:`write_sanitized_copy`)."""
    with ReadOnlyDatabase(data.path) as src:
        schema = src.conn.execute(
            "SELECT type, name, sql FROM sqlite_master WHERE sql IS NOT NULL AND "
            "name NOT LIKE 'sqlite_%' AND type IN ('table', 'index')").fetchall()
        tables = [name for kind, name, _ in schema if kind == "table"]

        def change(con, _):
            for kind, _, sql in schema:
                if kind == "table":
                    con.execute(sql)
            for table in tables:
                if table in _REBUILT_TABLES:
                    continue
                cols = ", ".join(_q(r[1]) for r in src.conn.execute(
                    f"PRAGMA table_xinfo({_q(table)})") if r[6] == 0)  # no generated ones
                cur = src.conn.execute(f"SELECT {cols} FROM {_q(table)}")
                marks = ", ".join("?" * len(cur.description))
                con.executemany(f"INSERT INTO {_q(table)} ({cols}) VALUES ({marks})", cur)
            for kind, _, sql in schema:
                if kind == "index":
                    con.execute(sql)
            _sanitize(con, data, set(tables), pycolmap)

        dst.unlink(missing_ok=True)
        _edit(dst, change)


def _sanitize(con: sqlite3.Connection, data: DatabaseData, tables: set[str], pycolmap) -> None:
    """In the new copy: the cameras and images the reader kept, its keypoints and pairs."""
    con.execute("CREATE TEMP TABLE keep_cameras (id INTEGER PRIMARY KEY)")
    con.execute("CREATE TEMP TABLE keep_images (id INTEGER PRIMARY KEY)")
    con.executemany("INSERT INTO keep_cameras VALUES (?)", [(i,) for i in data.cameras])
    con.executemany("INSERT INTO keep_images VALUES (?)", [(i,) for i in data.images])
    con.execute("DELETE FROM cameras WHERE camera_id NOT IN (SELECT id FROM keep_cameras)")
    for cam in data.cameras.values():
        model_id = int(pycolmap.CameraModelId.__members__[cam.model].value)
        con.execute(
            "UPDATE cameras SET model=?, width=?, height=?, params=?, prior_focal_length=? "
            "WHERE camera_id=?",
            (model_id, cam.width, cam.height, np.asarray(cam.params, np.float64).tobytes(),
             int(cam.has_prior_focal_length), cam.camera_id))
    con.execute("DELETE FROM images WHERE image_id NOT IN (SELECT id FROM keep_images)")
    if "frame_data" in tables:
        con.execute("DELETE FROM frame_data WHERE sensor_type=0 AND "
                    "data_id NOT IN (SELECT id FROM keep_images)")
    con.executemany(
        "INSERT INTO keypoints (image_id, rows, cols, data) VALUES (?, ?, 2, ?)",
        [(image_id, int(xy.shape[0]), np.ascontiguousarray(xy, np.float32).tobytes())
         for image_id, xy in data.keypoints.items()])
    con.executemany(
        "INSERT INTO two_view_geometries (pair_id, rows, cols, data, config, F) "
        "VALUES (?, ?, 2, ?, ?, ?)",
        [(p.pair_id, p.num_inliers, np.ascontiguousarray(p.matches, np.uint32).tobytes(),
          p.config, np.ascontiguousarray(p.F, np.float64).tobytes()) for p in data.pairs])
