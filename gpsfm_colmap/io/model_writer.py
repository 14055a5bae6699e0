"""Write COLMAP models so that each one is complete or absent.

Every model is written by pycolmap into a hidden temporary folder inside the output folder (same
file system) and then renamed to ``OUT/<k>``; an interrupted run leaves no ``OUT/<k>`` behind
(the temporary folder is removed on the way out).  While the models are written, SIGINT and
SIGTERM are held back (for the few seconds writing takes) and acted on once every model is in
place, so the output folder holds either the previous run's models or all of this run's, never a
mix and never a half-renamed model.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..log import logger, quiet_pycolmap
from ..signals import signals_deferred


def prepare_output_path(output_path: str | os.PathLike, overwrite: bool = False) -> Path:
    """Create ``output_path`` if needed; refuse a file, or existing models unless ``overwrite``."""
    out = Path(output_path)
    try:
        is_file = out.exists() and not out.is_dir()
    except OSError as e:  # e.g. a name too long: pathlib's exists() raises
        raise UserError(f"Cannot use the output path {out}: {e.strerror}; "
                        "choose another --output_path.") from None
    if is_file:
        raise UserError(f"Output path {out} is a file; give a folder for the models.")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"Cannot create the output folder {out}: {e.strerror}; "
                        "choose another --output_path.") from None
    # (refused before the write probe below: a refused run leaves the folder as it was, its
    # modification time included)
    existing = sorted(p.name for p in out.iterdir() if p.is_dir() and p.name.isdigit())
    if existing and not overwrite:
        raise UserError(
            f"Output folder {out} already holds models ({', '.join(existing)}); "
            "choose another --output_path or pass --overwrite 1."
        )
    try:  # a real write, not os.access: root passes permission bits, not a read-only mount
        probe = tempfile.mkdtemp(prefix=".tmp-probe-", dir=out)
        os.rmdir(probe)
    except OSError as e:
        raise UserError(f"Output folder {out} is not writable ({e.strerror}); "
                        "choose another --output_path.") from None
    return out


def write_models(
    models: list, output_path: Path, binary: bool = True,
    projective: list[dict[str, np.ndarray]] | None = None,
) -> list[Path]:
    """Write ``models[k]`` (pycolmap.Reconstruction) to ``output_path/k``, each atomically.

    ``projective[k]``, if given, maps image names to (3, 4) projective cameras and is written as
    ``projective_cameras.txt`` in the same folder.  Models of an earlier run in ``output_path``
    with higher indices are removed (``prepare_output_path`` asked for ``overwrite``).
    """
    with signals_deferred("writing the models"):
        return _write_models(models, output_path, binary, projective)


def folder_mode() -> int:
    """Permission bits of a new folder under the current umask (``0o777 & ~umask``, as mkdir).

    ``tempfile.mkdtemp`` makes 0700 folders whatever the umask; a published model or report is
    given these bits instead, as COLMAP's own folders have (0755 under the usual umask 022).
    """
    mask = os.umask(0o077)  # reading the umask means setting it: put it straight back
    os.umask(mask)
    return 0o777 & ~mask


def publish_folder(tmp: Path, final: Path) -> None:
    """Rename the finished folder ``tmp`` to ``final`` (same file system), replacing an earlier
    ``final`` so that ``final`` is always either the old folder or the new one, never a mix."""
    if final.is_dir():
        old = Path(tempfile.mkdtemp(prefix=f".{final.name}.old-", dir=final.parent))
        os.replace(final, old / "previous")
        try:
            os.replace(tmp, final)
        except BaseException:
            os.replace(old / "previous", final)  # put the earlier folder back
            raise
        finally:
            shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


def _write_models(
    models: list, output_path: Path, binary: bool,
    projective: list[dict[str, np.ndarray]] | None,
) -> list[Path]:
    written = []
    for k, rec in enumerate(models):
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{k}-", dir=output_path))
        try:
            if binary:
                rec.write_binary(str(tmp))
            else:
                rec.write_text(str(tmp))
            if projective is not None and k < len(projective) and projective[k]:
                _write_projective(tmp / "projective_cameras.txt", projective[k])
            os.chmod(tmp, folder_mode())  # mkdtemp makes it 0700
            final = output_path / str(k)
            publish_folder(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        written.append(final)
        logger.info("wrote model %d: %s", k, final)
    for p in output_path.iterdir():
        if p.is_dir() and p.name.isdigit() and int(p.name) >= len(models):
            shutil.rmtree(p)
    return written


def _write_projective(path: Path, cameras: dict[str, np.ndarray]) -> None:
    with open(path, "w") as f:
        f.write("# Projective cameras after projective bundle adjustment, pixel coordinates:\n")
        f.write("# IMAGE_NAME P11 P12 P13 P14 P21 ... P34   (x ~ P X)\n")
        f.write("# X: the projective reconstruction's frame, not the model's coordinates (one 4x4 "
                "H gives P H ~ K [R | t] of the model's images)\n")
        for name, P in cameras.items():
            f.write(name + " " + " ".join(f"{v:.17g}" for v in np.asarray(P).ravel()) + "\n")


def colour_points(recs: list, image_path: Path) -> None:
    """Colour the points from the images found under ``image_path`` (cosmetic: a missing
    image, or a folder without the images, gives one warning, never a lost model)."""
    names = {rec.image(i).name for rec in recs for i in rec.reg_image_ids()}
    found = {n for n in names if (image_path / n).is_file()}
    if len(found) < len(names):
        logger.warning("%d of %d images not found under %s%s", len(names) - len(found),
                       len(names), image_path,
                       "; the points are not coloured" if not found else
                       "; their points keep the default colour")
    if not found:
        return
    with quiet_pycolmap():   # COLMAP logs one line per unreadable image itself
        for rec in recs:
            try:
                rec.extract_colors_for_all_images(str(image_path))
            except Exception as e:  # colours are cosmetic; never lose a model for them
                logger.warning("could not colour the points from %s: %s", image_path, e)
