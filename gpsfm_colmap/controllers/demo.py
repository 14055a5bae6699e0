"""``gpsfm-colmap demo``: a synthetic scene made by pycolmap, reconstructed, checked against truth.

The scene: one camera (SIMPLE_RADIAL, 1024x768, focal 1280 px) looking at random points from
``num_images`` positions, exhaustive matching, a fraction of wrong (outlier) matches, Gaussian
noise of 1 px on every keypoint, and — as COLMAP does for photos without EXIF — a database focal
of 1.2·max(w, h) with no prior flag, so the focal length must be found by self-calibration.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from ..evaluation import compare_to_ground_truth, format_comparison
from ..log import logger


def make_demo_database(path: Path, num_images: int = 24, seed: int = 0,
                       num_points: int = 1500, noise_px: float = 1.0,
                       inlier_match_ratio: float = 0.9,
                       principal_point_offset: tuple[float, float] = (0.0, 0.0)):
    """Write a synthetic COLMAP database at ``path``; returns the true pycolmap.Reconstruction.

    The database's camera is what COLMAP's feature extractor writes without a calibration
    (focal 1.2 × the larger side, principal point at the centre, no distortion); the true
    camera has focal 1280 px, distortion 0.01 and its principal point
    ``principal_point_offset`` px from the centre of the 1024 × 768 image.
    """
    import pycolmap

    pycolmap.set_random_seed(seed)
    opt = pycolmap.SyntheticDatasetOptions()
    opt.num_rigs = 1
    opt.num_cameras_per_rig = 1
    opt.num_frames_per_rig = num_images
    opt.num_points3D = num_points
    opt.camera_model_id = pycolmap.CameraModelId.SIMPLE_RADIAL
    dx, dy = principal_point_offset
    opt.camera_params = [1280.0, 512.0 + dx, 384.0 + dy, 0.01]
    opt.camera_has_prior_focal_length = False
    opt.inlier_match_ratio = inlier_match_ratio
    db = pycolmap.Database.open(str(path))
    try:
        truth = pycolmap.synthesize_dataset(opt, db)
        noise = pycolmap.SyntheticNoiseOptions()
        noise.point2D_stddev = noise_px
        pycolmap.synthesize_noise(noise, truth, db)
        for cam in db.read_all_cameras():
            cam.params = [1.2 * max(cam.width, cam.height), cam.width / 2, cam.height / 2, 0.0]
            cam.has_prior_focal_length = False
            db.update_camera(cam)
    finally:
        db.close()
    return truth


def run_demo(output_path: str | None = None, num_images: int = 24, seed: int = 0) -> dict:
    """Make the scene, run the mapper, print its accuracy; returns the accuracy dict.  A first
    demo after installing runs the numpy routes while a background process fills numba's
    cache (controllers.warm_kernels): the compile would be most of its time."""
    from ..estimators.kernels import compile_seconds
    from .mapper import MapperOptions, reconstruct
    from .warm_kernels import compile_in_background_if_cold

    compile_in_background_if_cold(default="background")

    tmp = None
    if output_path is None:
        tmp = tempfile.TemporaryDirectory(prefix="gpsfm_demo_")
        out = Path(tmp.name)
    else:
        out = Path(output_path)
        out.mkdir(parents=True, exist_ok=True)
    try:
        db_path = out / "database.db"
        if db_path.exists():
            db_path.unlink()
        logger.info("synthesising %d images into %s", num_images, db_path)
        truth = make_demo_database(db_path, num_images=num_images, seed=seed)
        t0, c0 = time.perf_counter(), compile_seconds()
        models = reconstruct(db_path, output_path=out / "sparse",
                             options=MapperOptions(seed=seed, overwrite=True))
        # (a first run after installing compiles numba's kernels: not the mapper's time)
        compiling = compile_seconds() - c0
        seconds = time.perf_counter() - t0 - compiling
        if not models:
            print("demo: no model was reconstructed")
            return {}
        acc = compare_to_ground_truth(models[0], truth, num_images=num_images)
        acc["seconds"], acc["compile_seconds"] = seconds, compiling
        print(f"demo: {format_comparison(acc)}, time {seconds:.2f} s"
              + (f" (and {compiling:.1f} s compiling numba's kernels, once after installing)"
                 if compiling >= 0.5 else ""))
        print(f"demo: true focal 1280 px, database guess {1.2 * 1024:g} px (no prior); "
              f"model written to {out / 'sparse' / '0'}" + (" (temporary)" if tmp else ""))
        return acc
    finally:
        if tmp is not None:
            tmp.cleanup()
