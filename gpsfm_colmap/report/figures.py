"""The report's figures, (a)-(f), as PNG files drawn with matplotlib's Agg canvas.

matplotlib is imported lazily (:func:`require_matplotlib`), and figures are drawn on the Agg
canvas directly (no pyplot, no global backend state).  :data:`FIGURES` lists what
:func:`~gpsfm_colmap.report.html.write_report` draws; it reads ``figures.FIGURES`` when it is
called, so to draw other figures patch ``gpsfm_colmap.report.figures.FIGURES`` (the package's
own ``FIGURES`` is the same list, but rebinding it changes nothing).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import UserError
from .reading import (
    cam_from_world,
    image_name,
    images_not_placed,
    metric_reprojection_errors,
    projective_parts,
)

if TYPE_CHECKING:  # (the results import no report)
    from ..controllers.results import MapperResult, ModelResult
    from ..processors.model_repair import VerificationStage
    from ..processors.verification import PairCheck

#: At most this many 3-D points are drawn in the top-down view (a random subsample).
MAX_POINTS_DRAWN = 20_000
#: At most this many images get a name label in the view graph.
MAX_LABELLED_IMAGES = 40
#: At most this many models get a panel of their own in the top-down view.
MAX_TOP_DOWN_PANELS = 3
#: At most this many models get a row of their own in the verification figure.
MAX_VERIFICATION_PANELS = 3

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
# (a) ADMM convergence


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
            curves.append((k, it_sigma, sigma, it, primal, dual, proj.admm_converged))
    if not curves:
        raise FigureSkipped("no model has an ADMM history (no triplet was optimised)")

    def positive(y: np.ndarray) -> np.ndarray:
        y = np.asarray(y, float).copy()
        y[~(y > 0)] = np.nan  # log axes: zero, negative and NaN are not drawn
        return y

    fig = _new_figure(Figure, (10, 4))
    ax1, ax2 = fig.subplots(1, 2)
    finals = []
    for k, it_sigma, sigma, it, primal, dual, converged in curves:
        colour = _MODEL_COLOURS[k % len(_MODEL_COLOURS)]
        ax1.semilogy(it_sigma, positive(sigma), color=colour, marker=".", ms=3,
                     label=f"model {k}")
        if primal.size:
            ax2.semilogy(it[: primal.size], positive(primal), color=colour,
                         label=f"primal, model {k}")
        if dual.size:
            ax2.semilogy(it[: dual.size], positive(dual), color=colour, ls="--",
                         label=f"dual, model {k}")
        finals.append(f"model {k}: {float(sigma[-1]):.1e} after {int(it_sigma[-1])} iterations"
                      + ("" if converged else " (stopped at the iteration cap)"))
    ax1.set(xlabel="ADMM iteration", ylabel="mean σ7/σ6 over triplets",
            title="rank-6 constraint (paper Fig. 2)")
    ax2.set(xlabel="ADMM iteration", ylabel="relative residual", title="primal / dual residuals")
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.savefig(path)
    capped = not all(c[-1] for c in curves)
    return ("Mean σ7/σ6 of the triplet matrices F_τ(k) per ADMM iteration (left; 0 when every "
            "triplet is exactly rank 6: on the Strecha scenes it ends between 1e-10 and 1e-8) "
            "and the relative primal and dual residuals (right). Final σ7/σ6: "
            + "; ".join(finals) + "."
            + (" ADMM stopping at its iteration cap is not a failure by itself: the cameras "
               "come from the rank-6 projection of the triplets, and the projective BA refines "
               "them; its reprojection error (figure c) tells whether they fit." if capped
               else ""))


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
    order = sorted(ids, key=lambda i: (image_name(result, i), i))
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
            ax.annotate(image_name(result, i), 1.08 * pos[i], fontsize=7, ha="center",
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
        top = histogram_top(err)
        ax.hist(np.clip(err, 0, top), bins=60, range=(0, top), color="tab:blue", alpha=0.8)
        mean, med = float(err.mean()), float(np.median(err))
        ax.axvline(mean, color="k", ls="--", lw=1, label=f"mean {mean:.3f} px")
        ax.axvline(med, color="tab:red", ls=":", lw=1, label=f"median {med:.3f} px")
        ax.legend(fontsize=8)
        beyond = int(np.sum(err > top))
        parts.append(f"{name}: {err.size} observations, mean {mean:.3f} px, median {med:.3f} px"
                     + (f", {beyond} beyond {top:.3g} px (in the last bin)" if beyond else ""))
    fig.savefig(path)
    return ("Reprojection error per observation, all models together (the x axis stops at the "
            "99.5th percentile, or at 10 times the 90th where a few gross errors lie far "
            "beyond; larger errors are in the last bin; these means are over observations, "
            "COLMAP's mean reprojection error in the table is over points): "
            + "; ".join(parts) + ".")


def histogram_top(err: np.ndarray) -> float:
    """Where a histogram of errors ``err`` (k,) ≥ 0 stops: the 99.5th percentile, but no
    farther than 10 times the 90th (a few gross errors, such as the projective BA's outliers
    under its redescending loss, would otherwise put every inlier in the first bin)."""
    top = float(np.percentile(err, 99.5))
    p90 = float(np.percentile(err, 90))
    if p90 > 0:
        top = min(top, 10.0 * p90)
    return top if top > 0 else 1.0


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
        R = np.array([cam_from_world(rec.images[i]).rotation.matrix() for i in ids], float)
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
    from ..estimators.efns import gold_standard_residuals

    data = result.data
    out = []
    for p in data.pairs:
        x1 = data.keypoints[p.image_id1][p.matches[:, 0]]
        x2 = data.keypoints[p.image_id2][p.matches[:, 1]]
        out.append(float(np.sqrt(np.mean(gold_standard_residuals(p.F, x1, x2)))))
    return np.array(out)


def plot_efns(result: MapperResult, Figure: Any, path: Path) -> str:
    efns = result.efns  # the EFNS stage's summary (empty when it did not run)
    after = np.asarray(efns.rms_after, float)
    if after.size == 0:
        raise FigureSkipped("EFNS was not run (use_efns off) or refined no pair")
    before = np.asarray(efns.rms_before, float)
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
    order = sorted(ids, key=lambda i: (image_name(result, i), i))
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
        ax.set_xticklabels([image_name(result, i) for i in order], rotation=90, fontsize=6)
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
# the figures of the report, in order

FigureFunction = Callable[[Any, Any, Path], str]

FIGURES: list[tuple[str, str, str, FigureFunction]] = [
    ("admm", "ADMM convergence", "admm_convergence.png", plot_admm_convergence),
    ("view_graph", "View graph and triplet cover", "view_graph.png", plot_view_graph),
    ("reprojection", "Reprojection error", "reprojection_error.png", plot_reprojection_errors),
    ("top_down", "Cameras and points, top-down", "top_down.png", plot_top_down),
    ("efns", "EFNS fundamental matrices", "efns.png", plot_efns),
    ("verification", "Verification: per-pair agreement", "verification.png", plot_verification),
]
