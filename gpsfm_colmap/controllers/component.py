"""The single-frame component mapper: one projective frame for the whole component.

    projective reconstruction (cover, ADMM, cameras, BA)       controllers.projective
    -> with the component's calibration decided (a cluster):
       the upgrade with known cameras                          processors.upgrade_choice
       else self-calibration (metric upgrade)                  processors.upgrade_choice
    -> upgrade choice (when self-calibration is unreliable)    processors.upgrade_choice
    -> principal points: free when the core tracks tell them   processors.principal_points
    -> metric refinement -> verification                       controllers.finish
    (-> once more from every valid triplet when no upgrade explains the images or the model
       fails verification; the better of the two is kept)
    -> final BA -> size check                                  controllers.finish
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from ..estimators.calibrated_pairs import CalibratedPairsOptions, calibrated_fundamental
from ..log import StageTimer, logger
from ..processors.principal_points import principal_point_stage
from ..processors.upgrade_choice import (
    calibrated_cameras,
    calibrated_upgrade,
    choose_upgrade,
    self_calibration_stage,
)
from ..scene.component import ComponentProblem
from ..scene.tracks import longest_tracks_per_view
from ..scene.view_graph import ViewGraph
from .finish import ComponentInputs, Start, finish, refine_and_verify
from .options import MapperOptions
from .plan import ClusterDecision, RunPlan
from .projective import ProjectiveOptions, ProjectiveResult, projective_reconstruction
from .results import ModelResult

#: Blocks until the decision for this component is known (a cluster's: the first cluster's
#: principal-point test and calibration); None: the component decides its own.
AwaitDecision = Callable[[], "ClusterDecision | None"]


def reconstruct_component(inputs: ComponentInputs, graph: ViewGraph, plan: RunPlan,
                          timer: StageTimer, final_ba: bool = True, retry: bool | None = None,
                          await_decision: AwaitDecision | None = None) -> ModelResult | None:
    """One view-graph component (``graph``) in one projective frame; None when it gives no
    model.  ``retry``: build the projective reconstruction once more from every valid triplet
    when the first gives no usable model (default: ``projective_retry``).  ``final_ba``: run
    the final BA (a cluster's is the merged model's).  ``await_decision``: called at most
    once, before the first metric upgrade (the stages before do not use the decision)."""
    options = plan.options
    problem = component_problem(inputs, graph, options)
    attempts = projective_attempts(options, options.projective_retry if retry is None
                                   else retry)
    best: ModelResult | None = None
    why = ""
    decided: list = []  # the decision, once asked for

    def decide(p: RunPlan) -> RunPlan:
        if await_decision is None:
            return p
        if not decided:
            decided.append(await_decision())
        return p.under(decided[0])

    for attempt, projective_options in enumerate(attempts):
        last = attempt == len(attempts) - 1
        m = reconstruct_frame(problem, projective_options, graph, inputs, plan, timer, last,
                              decide)
        if m is not None:
            m.rebuilt_because = why
            if best is None or agreement(m) > agreement(best):
                best = m
        if best is not None and (best.verified or last):
            break
        why = ("the minimal cover gave no usable model (see the lines above)" if m is None else
               "the first model failed verification: " + m.verification.final.describe(
                   {i: im.name for i, im in inputs.data.images.items()}, max_items=3))
        logger.warning("%s; building the projective reconstruction again from every valid "
                       "triplet", why)
    if best is None:
        return None
    if not final_ba:  # (a cluster: the size check only)
        return best if best.reconstruction.num_reg_images() >= options.min_model_size else None
    return finish(best, plan.decided(best.principal_points).metric_ba(), options, timer)


def reconstruct_frame(problem: ComponentProblem, projective_options: ProjectiveOptions,
                      graph: ViewGraph, inputs: ComponentInputs, plan: RunPlan,
                      timer: StageTimer, last: bool,
                      decide: Callable[[RunPlan], RunPlan] = lambda p: p
                      ) -> ModelResult | None:
    """One projective reconstruction, its metric upgrade, refinement and verification; None
    when it places too few images, when no upgrade explains the images (unless ``last``) or
    when nothing is left to refine.  ``decide``: the plan with the cluster decision, applied
    from the metric upgrade on: with a calibration, the upgrade with known cameras
    (processors.upgrade_choice.calibrated_upgrade; no self-calibration, upgrade choice or
    principal-point test), and where it does not explain the images, self-calibration."""
    options, data = plan.options, inputs.data
    image_ids = problem.image_ids
    with timer("projective reconstruction"):
        proj = projective_stage(problem, projective_options)
    if proj.registered.sum() < options.min_model_size:
        logger.warning("component of %d images: only %d placed", len(image_ids),
                       int(proj.registered.sum()))
        return None
    plan = decide(plan)
    choice = pp_test = sc = None
    if plan.calibration is not None:  # calibrated once: the upgrade with known cameras
        with timer("upgrade with the calibration"):
            choice = calibrated_upgrade(problem, proj, data, plan.calibration,
                                        options.upgrade_choice(plan.metric_ba()))
        if not _explains_all(choice) and options.calibrated_pairs.enabled:
            problem, proj, choice = _with_calibrated_pairs(
                problem, proj, choice, projective_options, graph, inputs, plan, timer)
        if choice is None or not choice.explains_core:
            logger.warning("the component's calibration does not explain this part of it; it "
                           "self-calibrates on its own")
            choice, plan = None, plan.uncalibrated()
        elif choice.projective is not None:  # the views that agree with it only
            proj = choice.projective
    if choice is None:
        with timer("self-calibration"):
            sc = self_calibration_stage(problem, proj, data, options.upgrade_choice(
                plan.metric_ba()))
        with timer("upgrade choice"):
            choice = choose_upgrade(problem, proj, sc, data, options.upgrade_choice(
                plan.metric_ba()))
        if choice.projective is not None:  # the consistent block's upgrade: its views only
            proj, sc = choice.projective, choice.self_calibration
        if not (choice.explains_core or last):
            logger.info("no metric upgrade explains half of the core observations (best %d "
                        "of %d)", choice.candidates[choice.chosen].explained,
                        choice.core_observations)
            return None
        with timer("principal-point test"):
            pp_test = principal_point_stage(choice, problem.image_ids[proj.registered], data,
                                            plan.metric_ba())
        plan = plan.decided(pp_test)
    note = "" if choice.core_ba is None else (
        f"metric BA on the core tracks: {choice.core_ba.iterations} iterations, "
        f"{choice.core_ba.seconds:.2f} s")
    m = refine_and_verify(problem, Start(proj.registered, proj.unplaced, choice.K, choice.R,
                                         choice.t, choice.camera_params),
                          graph, inputs, plan, timer, core_ba_note=note)
    if m is None:
        return None
    m.projective, m.self_calibration, m.upgrade, m.principal_points = proj, sc, choice, pp_test
    return m


def _explains_all(choice) -> bool:
    """An upgrade with the calibration that explains the core tracks with every view."""
    return choice is not None and choice.explains_core and choice.projective is None


def _with_calibrated_pairs(problem: ComponentProblem, proj: ProjectiveResult, choice,
                           projective_options: ProjectiveOptions, graph: ViewGraph,
                           inputs: ComponentInputs, plan: RunPlan, timer: StageTimer):
    """The projective frame built again with the planar pairs' F from their essential matrix
    under the decided calibration (estimators.calibrated_pairs) and upgraded with it; the
    better of the two upgrades (every view explained first, then the most views, then the
    share of the core observations) with its problem and frame."""
    options = plan.options
    with timer("rebuild with calibrated planar pairs"):
        rebuilt = calibrated_problem(problem, graph, inputs, plan.calibration,
                                     options.calibrated_pairs, options.seed)
        if rebuilt is None:
            return problem, proj, choice
        proj2 = projective_stage(rebuilt, projective_options)
        if proj2.registered.sum() < options.min_model_size:
            return problem, proj, choice
        choice2 = calibrated_upgrade(rebuilt, proj2, inputs.data, plan.calibration,
                                     options.upgrade_choice(plan.metric_ba()))

    def merit(c, frame: ProjectiveResult) -> tuple:
        if c is None:
            return (False, -1, -1.0)
        upgraded = frame if c.projective is None else c.projective  # (a block: its views)
        return (bool(c.explains_core), int(upgraded.registered.sum()),
                c.candidates[0].explained / max(c.candidates[0].core_observations, 1))

    better = merit(choice2, proj2) > merit(choice, proj)
    logger.info("the frame built again with its planar pairs' F from their essential matrix: "
                "%s (%s)", "kept" if better else "not kept", "every view explained"
                if _explains_all(choice2) else "not every view explained")
    return (rebuilt, proj2, choice2) if better else (problem, proj, choice)


def calibrated_problem(problem: ComponentProblem, graph: ViewGraph, inputs: ComponentInputs,
                       calibration: dict[int, np.ndarray], options: CalibratedPairsOptions,
                       seed: int = 0) -> ComponentProblem | None:
    """``problem`` with the F of each pair of a configuration in ``options.configs`` from its
    essential matrix under ``calibration`` (camera_id -> (p,) parameters), estimated on the
    pair's inlier matches; None when no pair's F changed (none such, a camera without a
    calibration, RANSAC found none)."""
    data = inputs.data
    index = {int(i): k for k, i in enumerate(problem.image_ids)}
    cameras = calibrated_cameras(data, calibration)
    F_hat = dict(problem.F_hat)
    changed = 0
    for p in graph.pairs:
        if p.config not in options.configs:
            continue
        c1 = cameras.get(int(data.images[p.image_id1].camera_id))
        c2 = cameras.get(int(data.images[p.image_id2].camera_id))
        if c1 is None or c2 is None:
            continue
        m = p.matches.astype(np.intp)
        F = calibrated_fundamental(data.keypoints[p.image_id1][m[:, 0]],
                                   data.keypoints[p.image_id2][m[:, 1]], c1, c2, options,
                                   seed=int(seed) * 1000003 + p.pair_id)
        if F is None:
            continue
        key = (index[p.image_id1], index[p.image_id2])
        F_paper = F.T  # the paper's x_iᵀ F_ij x_j = 0; COLMAP's F of (id1, id2) is F_{id2 id1}
        old = F_hat[key]
        F_hat[key] = (F_paper if np.sum(F_paper * old) >= 0 else -F_paper) * np.linalg.norm(old)
        changed += 1
    logger.info("%d planar pairs' F from their essential matrix under the calibration", changed)
    return dataclasses.replace(problem, F_hat=F_hat) if changed else None


def agreement(m: ModelResult) -> float:
    """How well a model agrees with its pairs (to keep the better of two attempts)."""
    v = m.verification
    return 2.0 if v is None or v.passed else float(v.final.model_agreement)


def component_problem(inputs: ComponentInputs, graph: ViewGraph,
                      options: MapperOptions) -> ComponentProblem:
    """The component's F's in the paper's convention, their weights (inlier counts, times
    ``suspect_weight`` for the cleaning's suspects, times ``planar_weight`` for planar
    pairs), tracks and core tracks."""
    image_ids = graph.image_ids
    index = {int(i): k for k, i in enumerate(image_ids)}
    # The paper's convention: x_iᵀ F_ij x_j = 0; COLMAP's F of (id1, id2) is F_{id2 id1}.
    F_hat, weights = {}, {}
    for p in graph.pairs:
        i, j = index[p.image_id1], index[p.image_id2]
        F_hat[(i, j)] = inputs.F[p.pair_id].T
        weights[(i, j)] = float(p.num_inliers) * (
            options.suspect_weight if (p.image_id1, p.image_id2) in inputs.down_weighted
            else 1.0) * (options.planar_weight if p.config in (4, 6) else 1.0)
    sub = inputs.tracks.subset(image_ids.tolist())
    obs_view = np.searchsorted(image_ids, sub.obs_image_id)
    data = inputs.data
    cams = [data.cameras[data.images[int(i)].camera_id] for i in image_ids]
    sizes = np.array([[c.width, c.height] for c in cams], dtype=np.float64)
    # The projective core on a subset of the tracks (its BA is the costly part).
    core = longest_tracks_per_view(obs_view, sub.obs_track, sub.n_tracks,
                                   options.core_tracks_per_image)
    return ComponentProblem(image_ids, F_hat, weights, sub, obs_view, sizes, cams, core)


def projective_attempts(options: MapperOptions, retry: bool) -> list[ProjectiveOptions]:
    """The minimal triplet cover, then (``retry``) every valid triplet: a projective
    reconstruction that no metric upgrade explains is built once more from a non-minimal
    cover (more redundancy in ADMM, another start for the projective BA)."""
    attempts = [options.projective]
    if retry and options.core_tracks_per_image > 0:
        attempts.append(dataclasses.replace(options.projective, cover=dataclasses.replace(
            options.projective.cover, minimal=False)))
    return attempts


def projective_stage(problem: ComponentProblem, options: ProjectiveOptions) -> ProjectiveResult:
    """GPSfM on the core tracks: cover, ADMM, cameras, triangulation, projective BA."""
    co, sub = problem.core_obs, problem.tracks
    proj = projective_reconstruction(
        problem.F_hat, problem.weights, problem.obs_view[co],
        problem.core_index[sub.obs_track[co]], sub.obs_xy[co],
        n_views=len(problem.image_ids), image_sizes=problem.sizes, options=options)
    logger.info("projective reconstruction: %d/%d images, %d of %d tracks, median "
                "reprojection error %.3f px", int(proj.registered.sum()), len(problem.image_ids),
                int(problem.core.sum()), sub.n_tracks, float(np.nanmedian(proj.obs_residual_px)))
    return proj
