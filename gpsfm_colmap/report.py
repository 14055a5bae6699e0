"""Diagnostics report of a mapper run: ``report.html`` with PNG figures.

:func:`write_report` turns a :class:`~gpsfm_colmap.controllers.mapper.MapperResult` into a folder

    report_dir/report.html
    report_dir/admm_convergence.png    (a) mean σ7/σ6 over triplets per ADMM iteration + residuals
    report_dir/view_graph.png          (b) view graph, the triplet cover (the paper's Fig. 1) and
                                           the pairs that contradict the model
    report_dir/reprojection_error.png  (c) reprojection errors after projective and metric BA
    report_dir/top_down.png            (d) cameras and points seen from above
    report_dir/efns.png                (e) Gold-Standard RMS per pair, COLMAP's F against EFNS
    report_dir/verification.png        (f) per pair, the share of its matches that agree with
                                           the model; per image, its matches in contradicting
                                           pairs

The result is read as the mapper builds it (``ModelResult`` and its stage results); only the
stages that can be switched off (``metric``, ``verification``, ``upgrade``) may be ``None``.
The folder is written beside its final place and renamed, so a report is complete or absent.
A figure whose data is missing (EFNS off, verification off, no model, ...) is skipped with a
note in the HTML.

matplotlib is an optional extra (``pip install 'gpsfm-colmap[report]'``); it is imported only
here, lazily, and drawn with the Agg canvas directly (no pyplot, no global backend state).
"""

from __future__ import annotations

import datetime as _dt
import html
import importlib
import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import UserError
from .io.model_writer import folder_mode, publish_folder
from .log import logger
from .scene.camera import mean_focal_length

if TYPE_CHECKING:  # the report is imported lazily by the mapper; no import cycle at run time
    from .controllers.mapper import MapperResult, ModelResult, VerificationStage
    from .processors.verification import PairCheck, VerificationResult

REPORT_NAME = "report.html"
#: At most this many 3-D points are drawn in the top-down view (a random subsample).
MAX_POINTS_DRAWN = 20_000
#: At most this many images get a name label in the view graph.
MAX_LABELLED_IMAGES = 40
#: At most this many models get a panel of their own in the top-down view.
MAX_TOP_DOWN_PANELS = 3
#: At most this many models get a row of their own in the verification figure.
MAX_VERIFICATION_PANELS = 3
#: At most this many contradicting pairs are listed per model in the HTML.
MAX_PAIRS_LISTED = 10

_MATPLOTLIB_MESSAGE = ("The report (--report_path) needs matplotlib, which is not installed: "
                       "pip install 'gpsfm-colmap[report]' (nothing was written).")
_MODEL_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:olive",
                  "tab:cyan", "tab:pink")


class FigureSkipped(Exception):
    """A figure has no data to draw; the message says why (it goes into the report)."""


@dataclass
class FigureEntry:
    """One figure of the report: the PNG written (or None) and its caption or skip note."""

    key: str
    title: str
    filename: str | None
    caption: str


# ---------------------------------------------------------------------------------------------
# matplotlib, lazily


def require_matplotlib() -> Any:
    """matplotlib's ``Figure`` class with the Agg canvas, or :class:`UserError` if it is missing.

    Called before a run that is to write a report (``reconstruct(report_path=...)``), so that a
    missing matplotlib is found before anything runs or is written, and again by
    :func:`write_report`.
    """
    try:
        importlib.import_module("matplotlib")
        figure = importlib.import_module("matplotlib.figure")
        importlib.import_module("matplotlib.backends.backend_agg")
    except ImportError:
        raise UserError(_MATPLOTLIB_MESSAGE) from None
    return figure.Figure


def _new_figure(Figure: Any, figsize: tuple[float, float]) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = Figure(figsize=figsize, dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


# ---------------------------------------------------------------------------------------------
# reading the result


def _image_name(result: MapperResult, image_id: int) -> str:
    im = result.data.images.get(int(image_id))
    return im.name if im is not None else f"image {image_id}"


def _names(result: MapperResult) -> dict[int, str]:
    return {int(i): im.name for i, im in result.data.images.items()}


def images_not_placed(result: MapperResult) -> dict[int, str]:
    """image_id -> why, for every database image in no model.

    ``result.unplaced`` first; then images the metric BA deregistered
    (``ModelResult.metric.deregistered_image_ids``) and images the verification removed
    (``ModelResult.verification.removed_image_ids``); then any other image in no model.
    """
    reasons = {int(i): str(why) for i, why in result.unplaced.items()}
    placed: set[int] = set()
    for m in result.models:
        if m.metric is not None:
            for i in m.metric.deregistered_image_ids:
                reasons.setdefault(int(i), "removed by the metric bundle adjustment (bogus "
                                           "camera or too few observations)")
        if m.verification is not None:
            for i in m.verification.removed_image_ids:
                reasons.setdefault(int(i), "removed by the verification (its verified pairs "
                                           "contradict its placement)")
        if m.written:  # a model that failed verification and was not written places nothing
            placed.update(int(i) for i in m.reconstruction.reg_image_ids())
    if result.models:
        for i in result.data.images:
            if int(i) not in placed:
                reasons.setdefault(int(i), "in no model (no reason recorded)")
    return {i: why for i, why in sorted(reasons.items()) if i not in placed}


def _verification_status(m: ModelResult) -> str:
    """'verified', 'FAILED' or 'not checked' (verification off)."""
    if m.verification is None:
        return "not checked"
    return "verified" if m.verified else "FAILED"


def _cam_from_world(image: Any) -> Any:
    cfw = image.cam_from_world
    return cfw() if callable(cfw) else cfw


def model_statistics(rec: Any, n_images_total: int) -> dict[str, Any]:
    """COLMAP-style numbers of one ``pycolmap.Reconstruction`` (those of the summary table)."""
    n_points = int(rec.num_points3D())
    return {
        "registered": int(rec.num_reg_images()),
        "total": int(n_images_total),
        "points": n_points,
        "observations": int(rec.compute_num_observations()),
        "mean_track_length": float(rec.compute_mean_track_length()) if n_points else float("nan"),
        "mean_reprojection_error": (float(rec.compute_mean_reprojection_error()) if n_points
                                    else float("nan")),
        "focal_lengths": sorted(mean_focal_length(c) for c in rec.cameras.values()),
    }


def metric_reprojection_errors(rec: Any) -> np.ndarray:
    """(n_obs,) reprojection error in pixels of every observation of ``rec``'s 3-D points."""
    xyz = {int(pid): np.asarray(p.xyz, float) for pid, p in rec.points3D.items()}
    errors = []
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        obs = image.get_observation_points2D()
        if len(obs) == 0:
            continue
        xy = np.array([p.xy for p in obs], float)
        X = np.array([xyz[int(p.point3D_id)] for p in obs], float)
        T = np.asarray(_cam_from_world(image).matrix(), float)  # (3, 4)
        Xc = X @ T[:, :3].T + T[:, 3]
        front = Xc[:, 2] > 1e-12
        if not front.any():
            continue
        uv = np.asarray(rec.cameras[image.camera_id].img_from_cam(Xc[front]), float)
        errors.append(np.linalg.norm(uv[:, :2] - xy[front], axis=1))
    return np.concatenate(errors) if errors else np.zeros(0)


# ---------------------------------------------------------------------------------------------
# (a) ADMM convergence


def projective_parts(m: ModelResult) -> list[tuple[Any, np.ndarray]]:
    """(ProjectiveResult, (n,) its views' image ids) of a model: its own projective
    reconstruction, or each of a partitioned model's clusters'."""
    if m.projective is not None:
        return [(m.projective, np.asarray(m.image_ids, dtype=np.int64))]
    return [(c.projective, np.asarray(c.image_ids, dtype=np.int64))
            for c in (m.clusters or []) if c is not None and c.projective is not None]


def plot_admm_convergence(result: MapperResult, Figure: Any, path: Path) -> str:
    curves = []
    for k, m in enumerate(result.models):
        for proj, _ in projective_parts(m):
            hist = proj.admm_history
            sigma = np.asarray(hist["sigma_ratio"], float)
            if sigma.size == 0:
                continue
            it_sigma = np.asarray(hist["sigma_iteration"], float)
            primal = np.asarray(hist["primal"], float)
            dual = np.asarray(hist["dual"], float)
            it = np.asarray(hist["iteration"], float)
            curves.append((k, it_sigma, sigma, it, primal, dual))
    if not curves:
        raise FigureSkipped("no model has an ADMM history (no triplet was optimised)")

    def positive(y: np.ndarray) -> np.ndarray:
        y = np.asarray(y, float).copy()
        y[~(y > 0)] = np.nan  # log axes: zero, negative and NaN are not drawn
        return y

    fig = _new_figure(Figure, (10, 4))
    ax1, ax2 = fig.subplots(1, 2)
    finals = []
    for k, it_sigma, sigma, it, primal, dual in curves:
        colour = _MODEL_COLOURS[k % len(_MODEL_COLOURS)]
        ax1.semilogy(it_sigma, positive(sigma), color=colour, marker=".", ms=3,
                     label=f"model {k}")
        if primal.size:
            ax2.semilogy(it[: primal.size], positive(primal), color=colour,
                         label=f"primal, model {k}")
        if dual.size:
            ax2.semilogy(it[: dual.size], positive(dual), color=colour, ls="--",
                         label=f"dual, model {k}")
        finals.append(f"model {k}: {float(sigma[-1]):.1e} after {int(it_sigma[-1])} iterations")
    ax1.set(xlabel="ADMM iteration", ylabel="mean σ7/σ6 over triplets",
            title="rank-6 constraint (paper Fig. 2)")
    ax2.set(xlabel="ADMM iteration", ylabel="relative residual", title="primal / dual residuals")
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.savefig(path)
    return ("Mean σ7/σ6 of the triplet matrices F_τ(k) per ADMM iteration (left; it falls "
            "towards machine precision when every triplet is rank 6) and the relative primal "
            "and dual residuals (right). Final σ7/σ6: " + "; ".join(finals) + ".")


# ---------------------------------------------------------------------------------------------
# (b) view graph and triplet cover


def _contradicting_pairs(m: ModelResult) -> list[PairCheck]:
    """The pairs that disagree with the model in its final verification (none when off)."""
    return [] if m.verification is None else m.verification.final.disagreeing_pairs


def plot_view_graph(result: MapperResult, Figure: Any, path: Path) -> str:
    from matplotlib.collections import LineCollection, PolyCollection

    pairs = result.data.pairs
    ids = {int(i) for i in result.data.images}
    for p in pairs:
        ids.update((int(p.image_id1), int(p.image_id2)))
    if not pairs or len(ids) < 2:
        raise FigureSkipped("the database has no usable image pairs")
    order = sorted(ids, key=lambda i: (_image_name(result, i), i))
    angle = 2 * np.pi * np.arange(len(order)) / len(order)
    pos = {i: np.array([np.cos(a), np.sin(a)]) for i, a in zip(order, np.pi / 2 - angle)}

    fig = _new_figure(Figure, (7.5, 7.5))
    ax = fig.subplots()
    inliers = np.array([float(p.num_inliers) for p in pairs])
    width = 0.3 + 2.7 * inliers / max(inliers.max(), 1.0)
    segs = [(pos[int(p.image_id1)], pos[int(p.image_id2)]) for p in pairs]
    ax.add_collection(LineCollection(segs, linewidths=width, colors="0.45",
                                     alpha=0.5 if len(pairs) < 500 else 0.2, zorder=1))
    n_triplets = []
    for k, m in enumerate(result.models):
        polys = []
        for proj, view_ids in projective_parts(m):
            trip = np.asarray(proj.triplets, dtype=np.int64).reshape(-1, 3)
            polys += [[pos[int(view_ids[v])] for v in t] for t in trip]
        if polys:
            colour = _MODEL_COLOURS[k % len(_MODEL_COLOURS)]
            ax.add_collection(PolyCollection(polys, facecolors=colour, edgecolors=colour,
                                             alpha=0.18, linewidths=0.8, zorder=2))
        n_triplets.append(len(polys))
    # The pairs the view-graph cleaning removed (or down-weighted) before the reconstruction.
    removed = list(result.cleaning.suspects) if result.cleaning is not None else []
    removed = [c for c in removed if int(c.image_id1) in pos and int(c.image_id2) in pos]
    if removed:
        ax.add_collection(LineCollection(
            [(pos[int(c.image_id1)], pos[int(c.image_id2)]) for c in removed],
            colors="darkorange", linewidths=1.0, linestyles="dotted", zorder=1.5,
            label=f"pairs {result.cleaning.action} by the view-graph cleaning ({len(removed)})"))
    # The pairs each model's final verification found contradicting it.
    bad = [c for m in result.models for c in _contradicting_pairs(m)]
    if bad:
        ax.add_collection(LineCollection(
            [(pos[int(c.image_id1)], pos[int(c.image_id2)]) for c in bad], colors="red",
            linewidths=1.4, linestyles="dashed", zorder=2.5,
            label=f"pairs that contradict the model ({len(bad)})"))
    failing = {int(i) for m in result.models if m.verification is not None
               for i in m.verification.final.failed_image_ids}
    unplaced = set(images_not_placed(result))
    xy = np.array([pos[i] for i in order])
    red = np.array([i in unplaced for i in order])
    ax.scatter(xy[~red, 0], xy[~red, 1], s=30, c="tab:blue", zorder=3, label="placed")
    if red.any():
        ax.scatter(xy[red, 0], xy[red, 1], s=45, c="red", marker="X", zorder=4, label="not placed")
    if failing:
        f_xy = np.array([pos[i] for i in order if i in failing])
        ax.scatter(f_xy[:, 0], f_xy[:, 1], s=160, facecolors="none", edgecolors="red",
                   linewidths=1.5, zorder=4, label="placed, but its pairs contradict it")
    if len(order) <= MAX_LABELLED_IMAGES:
        for i in order:
            ax.annotate(_image_name(result, i), 1.08 * pos[i], fontsize=7, ha="center",
                        va="center", color="red" if i in unplaced or i in failing else "black")
    ax.set_xlim(-1.3, 1.3)
    ax.set_ylim(-1.3, 1.3)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"view graph: {len(order)} images, {len(pairs)} usable pairs; "
                 f"triplet cover: {sum(n_triplets)} triplets")
    fig.savefig(path)
    if bad or failing:
        contradict = (f" Red dashed lines: the {len(bad)} pair(s) that contradict the model "
                      "(most of their matches disagree with the relative pose of the two "
                      "cameras in the model, final verification).")
        if failing:
            contradict += (f" Red rings: the {len(failing)} image(s) that fail the "
                           "verification.")
    elif any(m.verification is not None for m in result.models):
        contradict = " No pair contradicts the model (final verification)."
    else:
        contradict = " The model was not verified (--verify 0)."
    if removed:
        contradict += (f" Orange dotted lines: the {len(removed)} pair(s) the view-graph "
                       f"cleaning {result.cleaning.action} before the reconstruction (the "
                       "triplets through them contradict their matches).")
    return (f"Images on a circle (by name), lines = the {len(pairs)} usable verified pairs "
            f"(width ∝ inliers), filled triangles = the triplets of the cover that ADMM "
            f"optimised "
            f"({', '.join(f'model {k}: {n}' for k, n in enumerate(n_triplets)) or 'none'}); "
            f"images not placed (red ✕): {int(red.sum())}." + contradict)


# ---------------------------------------------------------------------------------------------
# (c) reprojection error histograms


def plot_reprojection_errors(result: MapperResult, Figure: Any, path: Path) -> str:
    proj_err, metric_err = [], []
    for m in result.models:
        for proj, _ in projective_parts(m):
            r = np.asarray(proj.obs_residual_px, float).ravel()
            proj_err.append(r[np.isfinite(r)])
        metric_err.append(metric_reprojection_errors(m.reconstruction))
    proj = np.concatenate(proj_err) if proj_err else np.zeros(0)
    metric = np.concatenate(metric_err) if metric_err else np.zeros(0)
    if proj.size == 0 and metric.size == 0:
        raise FigureSkipped("no model has reprojection errors")
    fig = _new_figure(Figure, (10, 3.8))
    axes = fig.subplots(1, 2)
    parts = []
    for ax, err, name in ((axes[0], proj, "projective BA"), (axes[1], metric, "metric BA")):
        ax.set(xlabel="reprojection error (px)", ylabel="observations", title=f"after {name}")
        if err.size == 0:
            ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
            parts.append(f"{name}: no data")
            continue
        top = float(np.percentile(err, 99.5))
        top = top if top > 0 else 1.0
        ax.hist(np.clip(err, 0, top), bins=60, range=(0, top), color="tab:blue", alpha=0.8)
        mean, med = float(err.mean()), float(np.median(err))
        ax.axvline(mean, color="k", ls="--", lw=1, label=f"mean {mean:.3f} px")
        ax.axvline(med, color="tab:red", ls=":", lw=1, label=f"median {med:.3f} px")
        ax.legend(fontsize=8)
        parts.append(f"{name}: {err.size} observations, mean {mean:.3f} px, median {med:.3f} px")
    fig.savefig(path)
    return ("Reprojection error per observation, all models together (the x axis stops at the "
            "99.5th percentile; larger errors are in the last bin; these means are over "
            "observations, COLMAP's mean reprojection error in the table is over points): "
            + "; ".join(parts) + ".")


# ---------------------------------------------------------------------------------------------
# (d) top-down view


def _top_down_basis(R: np.ndarray, centres: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(2, 3) rows: the plot's x and y directions, seen from above the cameras.

    "Up" is minus the mean camera y axis (COLMAP cameras look along +z with y down); the plot's
    y axis is the mean viewing direction in the ground plane.  When the cameras disagree on up,
    the ground plane is the points' two main directions (PCA).
    """
    up = -R[:, 1, :].mean(axis=0)        # rows of R are the camera axes in world coordinates
    view = R[:, 2, :].mean(axis=0)
    if np.linalg.norm(up) > 0.3:
        up /= np.linalg.norm(up)
        fwd = view - up * (view @ up)
        if np.linalg.norm(fwd) < 1e-6:
            fwd = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
        fwd /= np.linalg.norm(fwd)
        return np.stack([np.cross(fwd, up), fwd])
    data = points if len(points) >= 3 else centres
    data = data - data.mean(axis=0)
    _, _, Vt = np.linalg.svd(data, full_matrices=False)
    return Vt[:2]


def plot_top_down(result: MapperResult, Figure: Any, path: Path, seed: int = 0) -> str:
    models = [(k, m.reconstruction) for k, m in enumerate(result.models)
              if m.reconstruction.num_reg_images() > 0]
    if not models:
        raise FigureSkipped("no model was reconstructed")
    shown = models[:MAX_TOP_DOWN_PANELS]
    fig = _new_figure(Figure, (6.0 * len(shown), 6.0))
    axes = np.atleast_1d(fig.subplots(1, len(shown)))
    rng = np.random.default_rng(seed)
    drawn = []
    for ax, (k, rec) in zip(axes, shown):
        ids = list(rec.reg_image_ids())
        C = np.array([rec.images[i].projection_center() for i in ids], float)
        R = np.array([_cam_from_world(rec.images[i]).rotation.matrix() for i in ids], float)
        X = np.array([p.xyz for p in rec.points3D.values()], float).reshape(-1, 3)
        if len(X) > MAX_POINTS_DRAWN:
            X = X[rng.choice(len(X), MAX_POINTS_DRAWN, replace=False)]
        B = _top_down_basis(R, C, X)
        c2, x2, d2 = C @ B.T, X @ B.T, R[:, 2, :] @ B.T
        if len(x2):
            ax.scatter(x2[:, 0], x2[:, 1], s=0.5 if len(x2) > 5000 else 3.0, c="0.35",
                       alpha=0.5, linewidths=0, rasterized=True)
        both = np.concatenate([c2, x2]) if len(x2) else c2
        lo, hi = np.percentile(both, 1, axis=0), np.percentile(both, 99, axis=0)
        lo, hi = np.minimum(lo, c2.min(axis=0)), np.maximum(hi, c2.max(axis=0))
        span = float(max((hi - lo).max(), 1e-9))
        arrow = 0.06 * span * d2 / np.maximum(np.linalg.norm(d2, axis=1, keepdims=True), 1e-12)
        colour = _MODEL_COLOURS[k % len(_MODEL_COLOURS)]
        ax.quiver(c2[:, 0], c2[:, 1], arrow[:, 0], arrow[:, 1], angles="xy", scale_units="xy",
                  scale=1, color=colour, width=0.004, zorder=3)
        ax.scatter(c2[:, 0], c2[:, 1], s=18, c=colour, zorder=4)
        pad = 0.05 * span
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_aspect("equal")
        ax.set_title(f"model {k}: {len(ids)} cameras, {rec.num_points3D()} points"
                     + (f" ({len(X)} drawn)" if len(X) < rec.num_points3D() else ""))
        ax.tick_params(labelsize=7)
        drawn.append(f"model {k}")
    fig.savefig(path)
    more = (f" ({len(models) - len(shown)} smaller model(s) not drawn)"
            if len(models) > len(shown) else "")
    return ("Top-down view (ground plane orthogonal to the mean camera up direction) of the "
            f"camera centres with their viewing directions and the 3-D points, "
            f"{', '.join(drawn)}{more}; axes clipped to the 1st–99th percentile of the points.")


# ---------------------------------------------------------------------------------------------
# (e) EFNS before / after


def _colmap_rms(result: MapperResult) -> np.ndarray:
    """Gold-Standard RMS (px) of COLMAP's F on each usable pair's inliers (the 'before')."""
    from .estimators.efns import gold_standard_residuals

    data = result.data
    out = []
    for p in data.pairs:
        x1 = data.keypoints[p.image_id1][p.matches[:, 0]]
        x2 = data.keypoints[p.image_id2][p.matches[:, 1]]
        out.append(float(np.sqrt(np.mean(gold_standard_residuals(p.F, x1, x2)))))
    return np.array(out)


def plot_efns(result: MapperResult, Figure: Any, path: Path) -> str:
    efns = result.efns  # refine_fundamental_matrices' summary ({} when the mapper made none)
    after = np.asarray(efns["rms_after"] if efns else [], float)
    if after.size == 0:
        raise FigureSkipped("EFNS was not run (use_efns off) or refined no pair")
    before = np.asarray(efns["rms_before"], float)
    note = ""
    if before.size != after.size:
        try:  # the mapper did not record them: COLMAP's F on the same inliers
            before = _colmap_rms(result)
            note = " ('before' computed by the report from COLMAP's F on the pairs' inliers)"
        except Exception as e:
            raise FigureSkipped(f"no per-pair error of COLMAP's F to compare with ({e})") from None
        if before.size != after.size:
            raise FigureSkipped("the per-pair EFNS errors do not match the database's pairs")
    ok = np.isfinite(before) & np.isfinite(after)
    if not ok.any():
        raise FigureSkipped("no pair has a finite error before and after EFNS")
    b, a = before[ok], after[ok]
    fig = _new_figure(Figure, (5.5, 5.5))
    ax = fig.subplots()
    ax.scatter(b, a, s=10, alpha=0.6, c="tab:blue", linewidths=0)
    top = float(max(b.max(), a.max())) * 1.05
    ax.plot([0, top], [0, top], "k--", lw=1, label="y = x")
    ax.set(xlim=(0, top), ylim=(0, top), xlabel="COLMAP's F: Gold-Standard RMS (px)",
           ylabel="EFNS F: Gold-Standard RMS (px)", title=f"EFNS per pair ({ok.sum()} pairs)")
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path)
    better = int((a < b - 1e-9).sum())
    return (f"Gold-Standard (reprojection) RMS error of each pair's inliers under COLMAP's F "
            f"(x) and the EFNS maximum-likelihood F (y); {better} of {ok.sum()} pairs lie below "
            f"y = x (EFNS better); median {np.median(b):.3f} → {np.median(a):.3f} px{note}.")


# ---------------------------------------------------------------------------------------------
# (f) verification: per-pair agreement


def _pair_panel(ax: Any, stage: VerificationStage) -> tuple[int, int]:
    """Left panel: every checked pair, its matches (x, log) against its agreement (y).
    Returns (contradicting pairs, pairs) of the final check."""
    from matplotlib.ticker import PercentFormatter

    v = stage.final
    opt = v.options
    if stage.first is not stage.final and stage.first.pairs:  # the check before the repair
        ax.scatter([p.num_matches for p in stage.first.pairs],
                   [p.agreement for p in stage.first.pairs], s=34, facecolors="none",
                   edgecolors="0.55", linewidths=0.8, zorder=2,
                   label="first check (before the repair)")
    n = np.array([p.num_matches for p in v.pairs], float)
    a = np.array([p.agreement for p in v.pairs], float)
    twisted = np.array([p.twisted for p in v.pairs], bool)
    ok = a >= opt.min_pair_agreement
    for sel, colour, label in ((ok & ~twisted, "tab:green", "agree with the model"),
                               (~ok & ~twisted, "tab:red", "contradict the model")):
        if sel.any():
            ax.scatter(n[sel], a[sel], s=18, c=colour, alpha=0.75, zorder=3,
                       label=f"{label} ({int(sel.sum())})")
    if twisted.any():
        ax.scatter(n[twisted], a[twisted], s=60, marker="X", zorder=4,
                   c=np.where(ok[twisted], "tab:green", "tab:red"), edgecolors="k",
                   linewidths=0.5,
                   label=f"points behind a camera ({int(twisted.sum())})")
    ax.axhline(opt.min_pair_agreement, color="k", ls="--", lw=1,
               label=f"threshold {100 * opt.min_pair_agreement:.0f} %")
    if not v.pairs and not stage.first.pairs:
        ax.text(0.5, 0.5, "no pair was checked", ha="center", va="center",
                transform=ax.transAxes)
    else:
        ax.set_xscale("log")
    ax.set_ylim(-0.04, 1.06)
    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set(xlabel="inlier matches of the pair (log scale)",
           ylabel="its matches that agree with the model")
    ax.grid(True, which="both", alpha=0.3)
    # Below the axes: the pairs sit near 0 % and 100 %, a legend inside would hide them.
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=2)
    return int((~ok).sum()), len(v.pairs)


def _image_panel(ax: Any, result: MapperResult, stage: VerificationStage
                 ) -> tuple[int, int]:
    """Right panel: per image, the share of its matches in contradicting pairs.
    Returns (failed, suspect but not failed) images of the final check."""
    from matplotlib.patches import Patch
    from matplotlib.ticker import PercentFormatter

    v = stage.final
    opt = v.options
    repaired = stage.first is not stage.final
    ids = set(v.images) | (set(stage.first.images) if repaired else set())
    order = sorted(ids, key=lambda i: (_image_name(result, i), i))
    x = np.arange(len(order))
    failed = set(v.failed_image_ids)
    suspect = set(v.suspect_image_ids) - failed
    flagged = set(stage.removed_image_ids) | set(stage.replaced_image_ids)
    colour = ["tab:red" if i in failed else "tab:orange" if i in suspect else "tab:blue"
              for i in order]
    height = [v.images[i].disagreement if i in v.images else 0.0 for i in order]
    ax.bar(x, height, color=colour, width=0.8, zorder=2)
    handles = [Patch(color="tab:blue", label="supported by its pairs"),
               Patch(color="tab:orange", label="suspect (most of its matches contradict, "
                                                     "or misfit)"),
               Patch(color="tab:red", label="failed (no verified triplet supports it)")]
    if repaired:
        first = [(k, stage.first.images[i].disagreement) for k, i in enumerate(order)
                 if i in stage.first.images]
        handles.append(ax.scatter([k for k, _ in first], [d for _, d in first], marker="_",
                                  s=150, c="k", zorder=3, label="first check (before the repair)"))
    handles.append(ax.axhline(opt.max_image_disagreement, color="k", ls="--", lw=1,
                              label=f"threshold {100 * opt.max_image_disagreement:.0f} %"))
    if len(order) <= MAX_LABELLED_IMAGES:
        ax.set_xticks(x)
        ax.set_xticklabels([_image_name(result, i) for i in order], rotation=90, fontsize=6)
        for label, i in zip(ax.get_xticklabels(), order):
            if i in failed or i in suspect or i in flagged:
                label.set_color("red")
    else:
        ax.set_xticks([])
        ax.set_xlabel(f"{len(order)} images, by name")
    ax.set_xlim(-0.6, len(order) - 0.4)
    ax.set_ylim(0, 1.42)  # headroom for the legend
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set_ylabel("its matches in pairs that contradict the model")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(handles=handles, fontsize=7, loc="upper center", ncol=2)
    return len(failed), len(suspect)


def plot_verification(result: MapperResult, Figure: Any, path: Path) -> str:
    checked = [(k, m) for k, m in enumerate(result.models) if m.verification is not None]
    if not checked:
        raise FigureSkipped("no model was verified (verification off: --verify 0)"
                            if result.models else "no model was reconstructed")
    shown = checked[:MAX_VERIFICATION_PANELS]
    fig = _new_figure(Figure, (12.0, 4.8 * len(shown)))
    axes = fig.subplots(len(shown), 2, squeeze=False, gridspec_kw={"width_ratios": (1, 1.25)})
    parts = []
    for (ax1, ax2), (k, m) in zip(axes, shown):
        stage = m.verification
        v = stage.final
        n_bad, n_pairs = _pair_panel(ax1, stage)
        n_failed, n_suspect = _image_panel(ax2, result, stage)
        status = "verified" if m.verified else "FAILED verification"
        ax1.set_title(f"model {k} ({status}): {n_bad} of {n_pairs} pairs contradict the model",
                      fontsize=10)
        ax2.set_title(f"model {k}: per image, {n_failed} failed, {n_suspect} suspect",
                      fontsize=10)
        parts.append(f"model {k}: {status}, {100 * v.model_agreement:.0f} % of the matches "
                     f"agree, {n_bad} of {n_pairs} pairs contradict the model, {n_failed} "
                     "image(s) fail")
    fig.savefig(path)
    opt = shown[0][1].verification.final.options
    more = (f" ({len(checked) - len(shown)} smaller model(s) not drawn)"
            if len(checked) > len(shown) else "")
    first = ("Grey circles and black ticks: the first check, before the images that failed it "
             "were placed again or removed. "
             if any(m.verification.first is not m.verification.final for _, m in shown) else "")
    return ("Each verified pair of a model's images checked against the model. Left: x = its "
            "inlier matches (log scale), y = the share of them that agree with the model "
            f"(within {opt.max_epipolar_error_px:g} px of the epipolar geometry of the two "
            "cameras' relative pose in the model, and in front of both cameras). Green pairs "
            "agree; red ones, below the dashed line, contradict the model; ✕: pairs whose "
            "matches fit the epipolar geometry but lie behind a camera (a camera turned about "
            "the baseline). Right: per image, the share of its matches that lie in pairs that "
            "contradict the model; red: failed (in no verified triplet: its placement is not "
            "supported), orange: suspect (above the dashed line). A right model can have a few "
            "contradicting pairs (pairs matched on repeated structure); a misplaced camera has "
            "most of its pairs among them. " + first + "; ".join(parts) + more + ".")


# ---------------------------------------------------------------------------------------------
# HTML

FigureFunction = Callable[[Any, Any, Path], str]

FIGURES: list[tuple[str, str, str, FigureFunction]] = [
    ("admm", "ADMM convergence", "admm_convergence.png", plot_admm_convergence),
    ("view_graph", "View graph and triplet cover", "view_graph.png", plot_view_graph),
    ("reprojection", "Reprojection error", "reprojection_error.png", plot_reprojection_errors),
    ("top_down", "Cameras and points, top-down", "top_down.png", plot_top_down),
    ("efns", "EFNS fundamental matrices", "efns.png", plot_efns),
    ("verification", "Verification: per-pair agreement", "verification.png", plot_verification),
]

_CSS = """
body { font-family: sans-serif; max-width: 1100px; margin: 2em auto; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f2f2f2; } td.l, th.l { text-align: left; }
figure { margin: 1em 0 2em; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption, .note { font-size: 0.9em; color: #444; } .note { font-style: italic; }
"""


def _e(x: Any) -> str:
    return html.escape(str(x))


def _fmt(x: float, digits: int = 3) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def _table(header: list[str], rows: list[list[str]], left: int = 1) -> str:
    def cell(tag: str, i: int, v: str) -> str:
        cls = ' class="l"' if i < left else ""
        return f"<{tag}{cls}>{v}</{tag}>"

    head = "".join(cell("th", i, _e(h)) for i, h in enumerate(header))
    out = ["<table>", f"<tr>{head}</tr>"]
    for r in rows:
        out.append("<tr>" + "".join(cell("td", i, v) for i, v in enumerate(r)) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _pct(x: float) -> str:
    return f"{100 * x:.0f} %"


def _pairs_table(v: VerificationResult, names: dict[int, str]) -> str:
    """The strongest pairs of ``v`` that contradict the model."""
    rows = []
    for p in v.disagreeing_pairs[:MAX_PAIRS_LISTED]:
        rows.append([_e(names.get(p.image_id1, p.image_id1)),
                     _e(names.get(p.image_id2, p.image_id2)), str(p.num_matches),
                     _pct(p.agreement), _pct(p.epipolar_agreement), _fmt(p.median_error_px, 1),
                     "points behind a camera (a camera turned about the baseline)"
                     if p.twisted else ""])
    return _table(["image 1", "image 2", "matches", "agree with the model",
                   "fit its epipolar geometry", "median epipolar error (px)", "note"], rows,
                  left=2)


def _image_outcome(i: int, stage: VerificationStage) -> str:
    first, final = stage.first, stage.final
    out = []
    if i in stage.replaced_image_ids:
        out.append("placed again by absolute pose")
    if i in stage.removed_image_ids:
        out.append("removed from the model")
    if i in final.failed_image_ids:
        if first is not final:
            out.append("fails the final check")
        elif not final.model_supported:
            out.append("fails; left in the model (the model as a whole is not supported, so "
                       "nothing was repaired)")
        else:
            out.append("fails")
    elif i in final.suspect_image_ids:
        out.append("suspect in the final check")
    return "; ".join(out) or "kept (supported by its pairs in the final check)"


def cluster_worker_notes(m: ModelResult) -> dict[int, str]:
    """Cluster index -> what happened to its worker process, for the clusters of a
    partitioned model whose worker gave no answer (it died: the cluster was run again in the
    main process; it hung: the cluster was given up)."""
    stage = getattr(m, "cluster_stage", None)
    if stage is None:
        return {}
    notes = {}
    for k, why in sorted(stage.worker_errors.items()):
        notes[k] = why + (", run again in the main process" if k in stage.rerun_here else
                          ", given up")
    return notes


def _clusters_html(m: ModelResult, names: dict[int, str]) -> str:
    """The paragraph and table of a partitioned model's clusters and their merge."""
    accepted = {a.cluster: a for a in m.merge.alignments} if m.merge is not None else {}
    workers = cluster_worker_notes(m)
    rows = []
    for k, c in enumerate(m.clusters):
        a = accepted.get(k)
        if c is None:
            state, focal = "no verified model", "–"
        else:
            focal = ", ".join(f"{mean_focal_length(cam):.1f}"
                              for cam in c.reconstruction.cameras.values())
            state = ("reference frame" if a is not None and a.accepted and a.target < 0 else
                     f"merged (onto cluster {a.target + 1}; shared cameras "
                     f"{a.rotation_deg:.3f}°, "
                     f"centres {100 * a.centre_fraction:.2f} % of the extent)"
                     if a is not None and a.accepted else
                     f"not merged: {a.why}" if a is not None else "not merged")
        if k in workers:
            state += f"; {workers[k]}"
        rows.append([str(k + 1), str(len(c.image_ids)) if c is not None else "–",
                     str(c.reconstruction.num_reg_images()) if c is not None else "–",
                     _e(focal), _e(state)])
    return ("<p>This component was reconstructed as overlapping clusters (each its own "
            "projective reconstruction, metric upgrade and verification), merged by their "
            "shared images, then refined and verified as one model:</p>"
            + _table(["cluster", "images", "registered", "focal length(s) (px)", "merge"],
                     rows, left=1))


def _verification_html(result: MapperResult, k: int, m: ModelResult) -> list[str]:
    """Per model: the verification, the upgrade choice and the self-calibration."""
    names = _names(result)
    out = [f"<h3>Model {k}</h3>"]
    stage = m.verification
    if stage is None:
        out.append("<p>Verification: <b>not checked</b> (verification off: --verify 0).</p>")
    else:
        v = stage.final
        opt = v.options
        n_matches = sum(p.num_matches for p in v.pairs)
        line = (f"Verification: <b>{'verified' if m.verified else 'FAILED'}</b>: "
                f"{_pct(v.model_agreement)} of the {n_matches} matches between its images "
                f"agree with the model ({len(v.pairs)} pairs and {v.num_images} images "
                f"checked; {len(v.disagreeing_pairs)} pairs contradict the model).")
        if not m.verified:
            if not v.model_supported:
                line += (" The model as a whole is not supported by its pairs (under "
                         f"{_pct(opt.min_model_agreement)} of the matches agree, or under "
                         f"{_pct(opt.min_verified_fraction)} of its images are in verified "
                         "triplets).")
            if v.failed_image_ids:
                line += (f" {len(v.failed_image_ids)} image(s) fail: "
                         + _e(", ".join(names.get(i, str(i)) for i in v.failed_image_ids))
                         + ".")
            if v.misfit_image_ids:
                line += (f" {len(v.misfit_image_ids)} image(s) are misfit (bent): "
                         + _e(", ".join(names.get(i, str(i)) for i in v.misfit_image_ids))
                         + ".")
            line += (" A model that fails is not written (unless --write_unverified 1), and "
                     "the mapper's exit status is 3.")
        out.append(f"<p>{line}</p>")
        listed = list(dict.fromkeys(
            [*stage.first.suspect_image_ids, *v.suspect_image_ids, *stage.replaced_image_ids,
             *stage.removed_image_ids]))
        if listed:
            rows = []
            for i in listed:
                check = stage.first.images.get(i)
                check = v.images.get(i) if check is None else check
                state = ("failed: no verified triplet supports it"
                         if i in stage.first.failed_image_ids else
                         f"misfit: the model explains its pairs {check.misfit_ratio:.1f}× "
                         "worse than their own F's (bent)"
                         if i in stage.first.misfit_image_ids and check is not None else
                         "suspect: most of its matches contradict the model"
                         if i in stage.first.suspect_image_ids else "passed")
                rows.append([_e(names.get(i, str(i))), str(i),
                             _pct(check.disagreement) if check is not None else "–",
                             _e(state), _e(_image_outcome(i, stage))])
            out.append("<p>Images that failed the verification, or were placed again or "
                       "removed by it:</p>")
            out.append(_table(["image", "id", "its matches in contradicting pairs (first check)",
                               "first check", "outcome"], rows, left=5))
        if v.disagreeing_pairs:
            more = (f" ({MAX_PAIRS_LISTED} of {len(v.disagreeing_pairs)} shown)"
                    if len(v.disagreeing_pairs) > MAX_PAIRS_LISTED else "")
            out.append(f"<p>Strongest pairs that contradict the model{more}"
                       + (" (a right model can have some: pairs matched on repeated "
                          "structure)" if m.verified else "") + ":</p>")
            out.append(_pairs_table(v, names))
        if stage.first is not v and stage.first.disagreeing_pairs:
            out.append("<p>Before the repair (first check), the strongest pairs that "
                       f"contradicted the model ({_pct(stage.first.model_agreement)} of the "
                       "matches agreed then):</p>")
            out.append(_pairs_table(stage.first, names))

    up = m.upgrade
    if up is not None and len(up.candidates) > 1:
        rows = [[str(j), _e(c.method + (" (largest consistent block)" if c.block else "")),
                 f"{c.explained} / {c.core_observations}",
                 _pct(c.explained / max(c.core_observations, 1)),
                 "chosen" if j == up.chosen else ""]
                for j, c in enumerate(up.candidates)]
        out.append(f"<p>Metric upgrade: {len(up.candidates)} candidates were tried (the "
                   "self-calibration was not reliable, so the images decided); each was "
                   "refined by a metric BA on the core tracks and scored by the core "
                   "observations it explains (within the filter threshold). "
                   + ("The chosen one explains more than half of them."
                      if up.explains_core else
                      "<b>None explains half of them</b>: the metric upgrade is doubtful.")
                   + "</p>")
        out.append(_table(["candidate", "method", "core observations explained", "share",
                           "chosen"], rows, left=2))
    if m.clusters is not None:
        out.append(_clusters_html(m, names))
    sc = m.self_calibration
    if sc is None:
        return out
    focal = ", ".join(f"{float(f):.1f}" for f in np.atleast_1d(sc.focal))
    out.append(f"<p>Self-calibration: {_e(sc.method or 'unnamed')}, "
               + ("reliable" if sc.reliable else
                  "<b>not reliable</b> (its calibration constraints did not fit, or points lay "
                  "behind the cameras)")
               + f"; focal length(s) {_e(focal)} px"
               + (f"; {len(sc.alternatives)} alternative upgrade(s)" if sc.alternatives else "")
               + ".</p>")
    return out


def _html(result: MapperResult, figures: list[FigureEntry]) -> str:
    from . import __version__

    n_total = len(result.data.images)
    body = ["<h1>gpsfm-colmap report</h1>",
            f"<p>Database: <code>{_e(result.data.path)}</code><br>"
            f"Written {_e(_dt.datetime.now().isoformat(timespec='seconds'))} by gpsfm-colmap "
            f"{_e(__version__)}.</p>"]

    body.append("<h2>Models</h2>")
    rows = []
    for k, m in enumerate(result.models):
        s = model_statistics(m.reconstruction, n_total)
        rows.append([str(k), f"{s['registered']} / {s['total']}", str(s["points"]),
                     str(s["observations"]), _fmt(s["mean_track_length"], 2),
                     _fmt(s["mean_reprojection_error"]),
                     _e(", ".join(f"{f:.1f}" for f in s["focal_lengths"])),
                     _verification_status(m)])
    if rows:
        body.append(_table(["model", "images registered / total", "points", "observations",
                            "mean track length", "mean reprojection error (px)",
                            "focal length(s) (px)", "verification"], rows))
        if not all(m.verified for m in result.models):
            body.append("<p class='note'>A model that FAILED verification is not written "
                        "unless --write_unverified 1; the output folders OUT/0, OUT/1, ... "
                        "then number only the verified models (the numbers here count every "
                        "model).</p>")
    else:
        body.append("<p class='note'>No model was reconstructed.</p>")

    efns = result.efns
    if efns and efns["pairs"]:
        body.append(f"<p>EFNS: {_e(efns['refined'])} of {_e(efns['pairs'])} pairs "
                    f"refined, {_e(efns['fallback'])} kept COLMAP's F.</p>")

    if result.models:
        body.append("<h2>Verification and metric upgrade</h2>")
        for k, m in enumerate(result.models):
            body.extend(_verification_html(result, k, m))

    if result.times:
        body.append("<h2>Time per stage</h2>")
        body.append(_table(["stage", "seconds"],
                           [[_e(k), f"{float(v):.2f}"] for k, v in result.times.items()]))

    unplaced = images_not_placed(result)
    body.append(f"<h2>Images not placed ({len(unplaced)})</h2>")
    if unplaced:
        body.append(_table(["image", "id", "reason"],
                           [[_e(_image_name(result, i)), str(i), _e(why)]
                            for i, why in sorted(unplaced.items())], left=3))
    else:
        body.append("<p>Every image is in a model.</p>")

    body.append("<h2>Figures</h2>")
    for f in figures:
        body.append(f"<h3>{_e(f.title)}</h3>")
        if f.filename:
            body.append(f'<figure><img src="{_e(f.filename)}" alt="{_e(f.title)}">'
                        f"<figcaption>{_e(f.caption)}</figcaption></figure>")
        else:
            body.append(f"<p class='note'>Not drawn: {_e(f.caption)}.</p>")
    return ("<!DOCTYPE html>\n<html lang='en'>\n<head><meta charset='utf-8'>"
            f"<title>gpsfm-colmap report</title><style>{_CSS}</style></head>\n<body>\n"
            + "\n".join(body) + "\n</body>\n</html>\n")


# ---------------------------------------------------------------------------------------------
# writing the folder


def _is_previous_report(folder: Path) -> bool:
    """True when ``folder`` holds nothing but what :func:`write_report` writes."""
    names = {f for _, _, f, _ in FIGURES} | {REPORT_NAME}
    return all(p.is_file() and p.name in names for p in folder.iterdir())


def prepare_report_path(report_dir: str | os.PathLike) -> Path:
    """Check that a report can go to ``report_dir`` (call it before a long run).

    The folder may be missing, empty, or hold an earlier report (it is replaced); anything else
    is a :class:`UserError`, so that a report never deletes a user's files.
    """
    d = Path(os.path.abspath(report_dir))
    cwd = Path.cwd()
    if d == cwd or d in cwd.parents:
        raise UserError(f"Report path {report_dir} is the current folder or above it; give a "
                        "new folder for the report.")
    if d.exists() and not d.is_dir():
        raise UserError(f"Report path {d} is a file; give a folder for the report.")
    if d.is_dir() and not _is_previous_report(d):
        raise UserError(f"Report folder {d} already holds other files; give a new or empty "
                        "folder (an earlier report there would be replaced).")
    parent = d.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"Cannot create the folder {parent} for the report: "
                        f"{e.strerror}.") from None
    if not os.access(parent, os.W_OK):
        raise UserError(f"Folder {parent} is not writable; the report cannot be written there.")
    return d


def write_report(result: MapperResult, report_dir: str | os.PathLike) -> Path:
    """Write ``report_dir/report.html`` and its PNG figures; returns the HTML file's path.

    ``result`` is the :class:`~gpsfm_colmap.controllers.mapper.MapperResult` of
    :func:`~gpsfm_colmap.controllers.mapper.run_mapper`.  Figures without data are skipped with
    a note.  The folder is assembled in a
    temporary folder beside ``report_dir`` and renamed into place: an earlier report there is
    replaced, and an interrupted run leaves the old report (or none), never half of one.

    Raises:
        UserError: matplotlib is missing, or ``report_dir`` is unusable (see
            :func:`prepare_report_path`).
    """
    Figure = require_matplotlib()
    final = prepare_report_path(report_dir)
    parent = final.parent
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=parent))
    try:
        entries = []
        for key, title, filename, draw in FIGURES:
            try:
                caption = draw(result, Figure, tmp / filename)
                entries.append(FigureEntry(key, title, filename, caption))
            except FigureSkipped as e:
                logger.info("report: %s not drawn: %s", title, e)
                entries.append(FigureEntry(key, title, None, str(e)))
            except Exception as e:  # a diagnostics figure must never cost the user the run
                logger.warning("report: %s could not be drawn: %s: %s", title, type(e).__name__,
                               e, exc_info=logger.isEnabledFor(logging.DEBUG))
                (tmp / filename).unlink(missing_ok=True)
                entries.append(FigureEntry(key, title, None,
                                           f"it could not be drawn ({type(e).__name__}: {e})"))
        (tmp / REPORT_NAME).write_text(_html(result, entries), encoding="utf-8")
        os.chmod(tmp, folder_mode())  # mkdtemp makes it 0700; the umask decides, as mkdir
        publish_folder(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    drawn = sum(e.filename is not None for e in entries)
    logger.info("wrote the report (%d of %d figures): %s", drawn, len(entries),
                final / REPORT_NAME)
    return final / REPORT_NAME


def log_summary(result: MapperResult, write_unverified: bool = False) -> None:
    """COLMAP-style summary: per model, per stage, and the images that were not placed."""
    n_images = len(result.data.images)
    names = {i: im.name for i, im in result.data.images.items()}
    lines = ["Summary:"]
    k = 0
    for m in result.models:
        rec = m.reconstruction
        focals = sorted({round(mean_focal_length(c), 1) for c in rec.cameras.values()})
        if m.written and (m.verified or write_unverified):
            label = f"model {k}"
            k += 1
        else:
            label = "model (not written)"
        if m.verification is not None:
            v = m.verification.final
            status = (f"verified ({100 * v.model_agreement:.0f} % of the matches between its "
                      "images agree with it)" if m.verified else
                      f"FAILED verification: {v.describe(names, max_items=3)}")
        else:
            status = "not verified (--verify 0)"
        if m.rebuilt_because:
            status += f"; built again from every valid triplet ({m.rebuilt_because})"
        if m.clusters is not None:
            merged = len(m.merge.merged_clusters) if m.merge is not None else 0
            status += (f"; reconstructed as {len(m.clusters)} overlapping clusters, {merged} "
                       "merged")
            workers = cluster_worker_notes(m)
            if workers:
                status += "".join(f"; cluster {k + 1}: {why}" for k, why in workers.items())
        up = m.upgrade
        if up is not None and up.candidates and not m.self_calibration_consistent:
            c = up.candidates[up.chosen]
            if c.block:
                status += (f"; metric upgrade from its largest consistently self-calibrating "
                           f"block ({int(m.projective.registered.sum())} images; the others "
                           "placed by absolute pose)")
            elif c.method.startswith("fixed_focal"):
                status += (f"; metric upgrade from a focal-length guess ({c.method[12:]}): "
                           "self-calibration found no consistent upgrade, and the metric BA "
                           "refined the guess")
        pp = getattr(m, "principal_points", None)
        if pp is not None and pp["free"]:
            offsets = []
            for cam in (rec.cameras[c] for c in pp["camera_params"] if c in rec.cameras):
                off = np.hypot(cam.principal_point_x - cam.width / 2.0,
                               cam.principal_point_y - cam.height / 2.0)
                offsets.append(f"{off:.1f}")
            status += (f"; principal point(s) refined, {', '.join(offsets)} px from the image "
                       "centre")
        repaired = getattr(m.projective, "repaired", None)
        if repaired:
            status += (f"; {len(repaired)} projective camera(s) placed again by resection "
                       "after the projective BA")
        lines.append(
            f"  {label}: {rec.num_reg_images()}/{n_images} images, "
            f"{rec.num_points3D()} points, {rec.compute_num_observations()} observations, "
            f"mean track length {rec.compute_mean_track_length():.2f}, "
            f"mean reprojection error {rec.compute_mean_reprojection_error():.3f} px, "
            f"focal length(s) {', '.join(f'{f:g}' for f in focals)} px; {status}"
        )
    if not result.models:
        lines.append("  no model")
    lines.append("  time per stage: " + ", ".join(
        f"{k} {v:.2f} s" for k, v in result.times.items()))
    if result.unplaced:
        lines.append(f"  images not placed: {len(result.unplaced)}")
        for image_id, why in sorted(result.unplaced.items())[:50]:
            lines.append(f"    {result.data.images[image_id].name}: {why}")
    for line in lines:
        logger.info(line)
