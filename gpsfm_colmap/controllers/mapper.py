"""The mapper: a COLMAP database in, COLMAP sparse models out.

``run_mapper`` is the stage sequence, as GLOMAP's ``GlobalMapper::Solve``: each numbered stage
is one call to an engine with its own options and a typed result, timed once::

    0. the run's plan: options resolved once (threads, seed)       controllers.plan
    1.-4. front end: read (read-only) + pair filter, view-graph     controllers.front_end
          cleaning, EFNS per pair, tracks + view graph
    5. the view-graph components to reconstruct                    controllers.front_end
    6. per component, one of two component mappers:
       - single frame: projective reconstruction, self-           controllers.component
         calibration, upgrade choice, principal points
       - partitioned (more than ~32 images): clusters, each as    controllers.partitioned
         above, on an executor's workers; merged
       and both: metric refinement, verification, final BA,       controllers.finish
       size check
    7. metric ambiguity check (collinear centres, no prior)        processors.metric_ambiguity

``reconstruct`` then writes OUT/0, OUT/1, ... (largest first, each complete or absent; a model
that failed verification only with ``write_unverified``, and the run exits 3).
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from ..errors import ExecutorUnavailable, UnverifiedModelError, UserError
from ..estimators.kernels import compile_seconds
from ..io.database import check_database_path, write_sanitized_copy
from ..io.model_writer import colour_points, prepare_output_path, write_models
from ..log import StageTimer, logger, progress, quiet_pycolmap
from ..processors.metric_ambiguity import metric_ambiguity
from ..processors.partition import needs_partition
from .component import reconstruct_component
from .finish import ComponentInputs
from .front_end import run_front_end, select_components
from .options import MapperOptions
from .partitioned import reconstruct_partitioned
from .plan import RunPlan, seed_pycolmap
from .results import MapperResult, ModelResult
from .warm_kernels import compile_in_background_if_cold

__all__ = ["MapperOptions", "MapperResult", "ModelResult", "reconstruct", "run_mapper"]


def run_mapper(
    database_path: str | os.PathLike, options: MapperOptions | None = None
) -> MapperResult:
    """The whole pipeline without writing anything: database in, reconstructions out."""
    options = options or MapperOptions()
    options.validate()
    with quiet_pycolmap():
        t_start, compiled = time.perf_counter(), compile_seconds()
        compile_in_background_if_cold()  # (GPSFM_COMPILE=background: a cold cache)
        plan = RunPlan.resolve(options)                                 # 0. the run's plan
        seed_pycolmap(plan.options.seed)
        options = plan.options
        timer, cluster_timer = StageTimer(), StageTimer()
        front = run_front_end(database_path, options, timer)            # 1.-4. front end
        data = front.data
        components, unplaced = select_components(front.graph, data, options)  # 5. components
        models: list[ModelResult] = []
        with tempfile.TemporaryDirectory(prefix="gpsfm_", ignore_cleanup_errors=True) as tmp:
            # pycolmap's track completion reads a database: a private copy, never the user's,
            # holding only what the reader accepted (COLMAP's C++ reader must not meet
            # damaged blobs).
            with timer("database copy"):
                database_copy = write_sanitized_copy(data, Path(tmp) / "database.db")
            inputs = ComponentInputs(data, front.tracks, front.F, front.down_weighted,
                                     database_copy)
            for k, comp in enumerate(progress(components, "components", unit="component")):
                label = f"component {k + 1}/{len(components)}"
                logger.info("%s: %d images", label, comp.size)
                graph = front.graph.subgraph(comp)
                try:                                                    # 6. per component
                    if needs_partition(comp.size, options.partition):
                        m = reconstruct_partitioned(inputs, graph, plan, timer, cluster_timer)
                    else:
                        m = reconstruct_component(inputs, graph, plan, timer)
                except ExecutorUnavailable:  # (an unreachable Dask scheduler): the user's
                    raise
                except Exception as e:  # one component's failure must not cost the others
                    logger.warning("%s (%d images) failed: %s: %s; no model for it", label,
                                   comp.size, type(e).__name__, e,
                                   exc_info=logger.isEnabledFor(logging.DEBUG))
                    unplaced.update({int(i): f"its component failed ({type(e).__name__}: {e})"
                                     for i in comp})
                    continue
                why = "its component could not be reconstructed" if m is None else \
                    metric_ambiguity(m.reconstruction, m.image_ids, data,   # 7. ambiguity
                                     options.min_centre_spread, label)
                if why:
                    unplaced.update({int(i): why for i in comp})
                    continue
                unplaced.update(m.unplaced)
                models.append(m)
        models.sort(key=lambda m: -m.reconstruction.num_reg_images())
        times = dict(timer.times)
        total = time.perf_counter() - t_start
        other = total - sum(times.values())
        if other >= 0.005:  # (the plan, the component selection, sorting, clean-up)
            times["other"] = other
        times["total"] = total
        return MapperResult(models, unplaced, times, data, front.efns, front.cleaning,
                            cluster_times=dict(cluster_timer.times),
                            compile_seconds=compile_seconds() - compiled)


def reconstruct(
    database_path: str | os.PathLike,
    image_path: str | os.PathLike | None = None,
    output_path: str | os.PathLike | None = None,
    options: MapperOptions | None = None,
    report_path: str | os.PathLike | None = None,
) -> dict[int, Any]:
    """Reconstruct a COLMAP database; returns ``{k: pycolmap.Reconstruction}`` (largest first).

    ``output_path``, if given, receives ``output_path/k`` per model, each written completely or
    not at all.  ``image_path``, if given, must be a folder (as COLMAP's mapper asks): the
    images found in it colour the points.  The database is only read.
    """
    options = options or MapperOptions()
    options.validate()
    check_database_path(database_path)  # a wrong path fails before the output folder is made
    if image_path is not None and not Path(image_path).is_dir():
        raise UserError(f"Image path {image_path} is not a folder; give the folder that colmap "
                        "feature_extractor read the images from, or leave --image_path out "
                        "(the points are then not coloured).")
    if report_path is not None:
        from ..report import require_matplotlib

        require_matplotlib()  # a missing matplotlib fails before anything runs or is written
    out = prepare_output_path(output_path, options.overwrite) if output_path else None
    if report_path is not None:
        from ..report import prepare_report_path

        report_path = prepare_report_path(Path(report_path))  # fail now, not after the run
    result = run_mapper(database_path, options)
    # A model that fails verification is never returned or written as a success.
    failed = [m for m in result.models if not m.verified]
    for m in failed:
        m.written = options.write_unverified
        if not m.written:  # its images are in no model the user gets
            result.unplaced.update({int(i): "its model failed verification and was not written"
                                    for i in m.reconstruction.reg_image_ids()})
    kept = [m for m in result.models if m.written]
    recs = [m.reconstruction for m in kept]
    for rec in recs:  # as COLMAP's mappers do: centred, camera centres spanning `extent` 10
        rec.normalize()  # (the projective cameras are in their own frame: left as they are)
    if image_path is not None:
        colour_points(recs, Path(image_path))
    from ..report import log_summary

    log_summary(result, options.write_unverified)
    if out is not None:
        if not recs and not failed:
            why = sorted({w for w in result.unplaced.values()})
            raise UserError("No model could be reconstructed; nothing was written "
                            f"(images not placed: {'; '.join(why[:3]) or 'none'}).")
        projective = None
        if options.write_projective:
            projective = []
            for m in kept:
                if m.projective is None:  # a partitioned model: one frame per cluster
                    logger.warning("write_projective: a model built from clusters has no "
                                   "single projective frame; no projective_cameras.txt for it")
                    projective.append({})
                    continue
                names = {int(i): result.data.images[int(i)].name for i in m.image_ids}
                projective.append({names[int(i)]: m.projective.P[v]
                                   for v, i in enumerate(m.image_ids)
                                   if m.projective.registered[v]})
        if recs:
            write_models(recs, out, binary=options.binary, projective=projective)
    if report_path is not None:
        from ..report import write_report

        write_report(result, Path(report_path))
    if failed:  # the models that passed (and, with write_unverified, the others) go with it
        raise UnverifiedModelError(_unverified_message(result, failed, options, out),
                                   models=dict(enumerate(recs)), result=result)
    return dict(enumerate(recs))


def _unverified_message(result: MapperResult, failed: list[ModelResult],
                        options: MapperOptions, out: Path | None) -> str:
    """One sentence per failed model: what disagrees, and whether it was written."""
    names = {i: im.name for i, im in result.data.images.items()}
    parts = []
    for m in failed:
        n = m.reconstruction.num_reg_images()
        fate = ("written anyway (--write_unverified 1)" if options.write_unverified and out
                else "returned anyway (in the exception's models)" if options.write_unverified
                else "not written (--write_unverified 1 writes it)" if out
                else "not returned (write_unverified returns it)")
        parts.append(f"a model of {n} images failed verification and was {fate}: "
                     f"{m.verification.final.describe(names, max_items=3)}")
    return "; ".join(parts) + "."
