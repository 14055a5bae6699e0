"""The mapper's front end, stages 1-4: the database read (read-only) and its pairs filtered, the
view-graph cleaning, EFNS for every usable pair, tracks and the view graph.  The mapper, the
``inspect`` command and the benchmarks run it alike."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

import numpy as np

from ..errors import UserError
from ..estimators.efns import efns_fundamental_batch
from ..io.database import DatabaseData, read_database
from ..log import StageTimer, logger
from ..processors.pair_filter import filter_pairs
from ..processors.view_graph_cleaning import ViewGraphCleaningResult, clean_view_graph
from ..scene.image_pair import Pair
from ..scene.tracks import Tracks, build_tracks
from ..scene.view_graph import ViewGraph
from .options import MapperOptions
from .results import EFNSSummary


@dataclass
class FrontEnd:
    """What stages 1-4 give the components."""

    data: DatabaseData  #: the database as read, its pairs filtered (and cleaned, if removing)
    cleaning: ViewGraphCleaningResult | None  #: the view-graph cleaning (None: off)
    #: (image_id1, image_id2) of the suspects the cover and ADMM down-weight.
    down_weighted: frozenset
    F: dict[int, np.ndarray]  #: pair_id -> (3, 3) F, x2ᵀ F x1 = 0 (EFNS's, else COLMAP's)
    efns: EFNSSummary
    pairs: list[Pair]  #: the usable pairs with the matches EFNS kept
    tracks: Tracks
    graph: ViewGraph


def run_front_end(database_path: str | os.PathLike, options: MapperOptions,
                  timer: StageTimer) -> FrontEnd:
    """Stages 1-4 in order, each timed once (``options`` resolved: RunPlan.options)."""
    with timer("read database"):                                    # 1. read (read-only)
        data = read_stage(database_path, options)
    cleaning = None
    if options.clean_view_graph:
        with timer("view-graph cleaning"):                          # 2. wrong pairs judged
            data, cleaning = view_graph_cleaning_stage(data, options)
    down_weighted = frozenset() if cleaning is None or options.remove_suspect_pairs else \
        frozenset((s.image_id1, s.image_id2) for s in cleaning.suspects)
    with timer("EFNS fundamental matrices"):                        # 3. EFNS per pair
        F, efns_summary = refine_fundamental_matrices(data, options)
        pairs = pairs_for_tracks(data, efns_summary, options)
    if not pairs:
        raise UserError(f"None of the {len(data.pairs)} usable pairs keeps "
                        f"{options.read.min_num_inliers} matches that fit its fundamental matrix.")
    with timer("tracks and view graph"):                            # 4. tracks, view graph
        tracks = build_tracks(data.keypoints, pairs, options.tracks, last=down_weighted)
        graph = ViewGraph.from_pairs(pairs)
    logger.info("%d tracks (mean length %.2f)", tracks.n_tracks,
                float(tracks.lengths.mean()) if tracks.n_tracks else 0.0)
    return FrontEnd(data, cleaning, down_weighted, F, efns_summary, pairs, tracks, graph)


def read_stage(database_path: str | os.PathLike, options: MapperOptions) -> DatabaseData:
    """The database, read-only, with the pairs whose matches disagree with their own F
    filtered out; a user's mistake (nothing extracted, nothing matched) is one sentence."""
    data = filter_pairs(read_database(database_path, options.read), options.pair_filter)
    why = nothing_to_map(data)
    if why:
        raise UserError(why)
    return data


def nothing_to_map(data: DatabaseData) -> str | None:
    """Why the database as read gives the mapper nothing to work on, as the sentence a user
    reads (what to run first); None when it has usable pairs."""
    if not data.images:
        return f"Database {data.path} has no images; run colmap feature_extractor first."
    if not data.keypoints:
        return f"Database {data.path} has no keypoints; run colmap feature_extractor."
    if data.num_verified_pairs == 0:
        return (f"Database {data.path} has no verified image pairs; "
                "run a colmap matcher (e.g. exhaustive_matcher) first.")
    if not data.pairs:
        reasons = ", ".join(f"{k}: {v}" for k, v in data.excluded.items())
        return f"None of the {data.num_verified_pairs} verified pairs can be used ({reasons})."
    return None


def view_graph_cleaning_stage(data: DatabaseData, options: MapperOptions
                              ) -> tuple[DatabaseData, ViewGraphCleaningResult]:
    """The suspects of processors.view_graph_cleaning; the database's pairs without them
    with ``remove_suspect_pairs`` (else all of them: the suspects are down-weighted)."""
    sizes = {i: (data.cameras[im.camera_id].width, data.cameras[im.camera_id].height)
             for i, im in data.images.items() if im.camera_id in data.cameras}
    result = clean_view_graph(data.pairs, data.keypoints, sizes, options.view_graph_cleaning)
    result.image_names = {i: im.name for i, im in data.images.items()}
    remove = options.remove_suspect_pairs
    result.action = "removed" if remove else "down-weighted"
    if result.suspects:
        logger.info("view-graph cleaning: %d of %d pairs %s (the triplets through them "
                    "contradict their matches: wrong but self-consistent pairs, e.g. repeated "
                    "structure, or ill-conditioned F's)%s", len(result.suspects),
                    result.num_pairs, "removed" if remove else
                    f"down-weighted ×{options.suspect_weight:g} in the triplet cover and ADMM",
                    f"; {len(result.kept_for_connectivity)} such pairs kept to keep the view "
                    "graph connected" if remove and result.kept_for_connectivity else "")
    return (dataclasses.replace(data, pairs=list(result.kept)) if remove else data), result


def refine_fundamental_matrices(
    data: DatabaseData, options: MapperOptions
) -> tuple[dict[int, np.ndarray], EFNSSummary]:
    """EFNS for every usable pair: pair_id -> F (x2ᵀ F x1 = 0), and a summary.

    The summary's ``inlier_masks`` maps pair_id -> (n_matches,) bool, the matches the
    estimate kept, for the pairs where EFNS dropped some (the others keep all).
    """
    F = {p.pair_id: p.F for p in data.pairs}
    summary = EFNSSummary(pairs=len(data.pairs))
    if not options.use_efns or not data.pairs:
        return F, summary
    x1s = [data.keypoints[p.image_id1][p.matches[:, 0]] for p in data.pairs]
    x2s = [data.keypoints[p.image_id2][p.matches[:, 1]] for p in data.pairs]
    F_init = [p.F for p in data.pairs]
    try:
        F_new, infos = efns_fundamental_batch(x1s, x2s, F_inits=F_init, options=options.efns)
    except (np.linalg.LinAlgError, ValueError, FloatingPointError) as e:
        logger.warning("EFNS failed (%s: %s); COLMAP's F used for every pair", type(e).__name__, e)
        summary.fallback = len(data.pairs)
        return F, summary
    for p, Fk, info in zip(data.pairs, F_new, infos):
        if info.converged and np.all(np.isfinite(Fk)):
            F[p.pair_id] = Fk
            summary.refined += 1
            if info.inlier_mask is not None and info.inlier_mask.shape == (p.num_inliers,) \
                    and not info.inlier_mask.all():
                summary.inlier_masks[p.pair_id] = info.inlier_mask
                summary.dropped_matches += int((~info.inlier_mask).sum())
        else:
            summary.fallback += 1
        summary.rms_after.append(float(info.rms_px))
        before = info.rms_px_init
        summary.rms_before.append(float(before) if before is not None else float("nan"))
    if summary.fallback:
        logger.info("EFNS did not converge on %d of %d pairs; COLMAP's F used there",
                    summary.fallback, len(data.pairs))
    n_matches = sum(p.num_inliers for p in data.pairs)
    logger.info("EFNS: %d of %d pairs refined; %d of %d matches (%.1f %%) farther than the "
                "outlier threshold from their F", summary.refined, len(data.pairs),
                summary.dropped_matches, n_matches,
                100.0 * summary.dropped_matches / max(n_matches, 1))
    return F, summary


def pairs_for_tracks(data: DatabaseData, summary: EFNSSummary, options: MapperOptions
                     ) -> list[Pair]:
    """The usable pairs with only the matches EFNS kept (pairs left with fewer than
    ``read.min_num_inliers`` are not used)."""
    if not options.tracks_from_efns_inliers:
        return list(data.pairs)
    out, lost = [], 0
    for p in data.pairs:
        mask = summary.inlier_masks.get(p.pair_id)
        q = p if mask is None else dataclasses.replace(p, matches=p.matches[mask])
        if q.num_inliers >= options.read.min_num_inliers:
            out.append(q)
        else:
            lost += 1
    if lost:
        logger.info("%d pairs have fewer than %d matches within the EFNS threshold; not used",
                    lost, options.read.min_num_inliers)
    return out


def select_components(graph: ViewGraph, data: DatabaseData, options: MapperOptions
                      ) -> tuple[list[np.ndarray], dict[int, str]]:
    """The view-graph components to reconstruct (``min_model_size`` images or more), and why
    every other image is not placed."""
    components = graph.components()
    logger.info("%d images, %d usable pairs, %d view-graph component(s): %s", len(data.images),
                len(graph.pairs), len(components), " ".join(str(c.size) for c in components))
    in_graph = set(graph.image_ids.tolist())
    unplaced: dict[int, str] = {
        i: ("it has no usable keypoints" if i not in data.keypoints else
            "in no usable verified pair") for i in data.images if i not in in_graph
    }
    for c in components:
        if c.size < options.min_model_size:
            unplaced.update({int(i): f"its view-graph component has only {c.size} image(s) "
                             f"(< {options.min_model_size})" for i in c})
    big = [c for c in components if c.size >= options.min_model_size]
    if not big:
        raise UserError(f"No view-graph component has {options.min_model_size} or more images; "
                        "this method needs image triplets (match more images).")
    return big, unplaced
