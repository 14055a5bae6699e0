"""Verification of a metric model against the verified pairs it came from.

A model can satisfy most of its own observations and still be wrong: a block of images turned
about the baseline (a *twisted* pair satisfies F too), a strip folded at a weak link, images
glued through pairs that matched repeated structure.  The bundle adjustment cannot see it:
its filter removes the observations that disagree.  The two-view geometries can: every verified
pair of the component says how its two images must sit relative to each other.

For each verified pair (i, j) whose two images are in the model, its inlier matches are tested
against the relative pose the model implies, ``R = R_j R_iᵀ``, ``t = t_j − R t_i``:

* the Sampson distance to the model's epipolar geometry ``E = [t]× R`` (in normalised camera
  coordinates, scaled by the mean focal length to pixels) is at most ``max_epipolar_error_px``;
* the match triangulates in front of both cameras (a twisted pose fails only this).

A pair *agrees* when at least ``min_pair_agreement`` of its matches pass.  Wrong but
self-consistent pairs (repeated structure; castle-P30 has 153 of 397) disagree with a right
model too, so one pair decides nothing, and neither does an image's share of disagreeing
matches (a right image can have most of its matches in wrong pairs).  What a right model has
and a wrong one lacks is *mutual* support: a verified triplet is three images whose three pairs
all agree, and triplets that share a pair are linked.  The images of the largest linked set of
verified triplets are verified; an image outside it (a misplaced or turned camera: all its
pairs disagree) or a second linked set (a block folded or turned against the rest: the pairs
across the fold disagree, one accidental agreeing pair does not make two triplets) fails,
unless its pairs with the verified images mostly agree (a sparse view graph leaves some images
out of every triplet; they join the verified set one by one).  A model fails when under
``min_model_agreement`` of all the matches between its images agree (a model wrong everywhere
has no majority to measure against) or when the verified images are fewer than
``min_verified_fraction`` of its images.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np


@dataclass
class VerificationOptions:
    """When a model is trusted."""

    #: Matches within this Sampson distance (px) of the model's epipolar geometry agree
    #: (COLMAP's two-view verification accepts inliers within 4 px of F).
    max_epipolar_error_px: float = 4.0
    #: A pair agrees with the model when this fraction of its matches agree.
    min_pair_agreement: float = 0.5
    #: An image whose disagreeing pairs hold more than this fraction of its matches is
    #: suspect even inside a verified triplet (a camera moved along a nearly straight flight
    #: line keeps its epipolar geometry with some neighbours): the mapper places it again by
    #: absolute pose.
    max_image_disagreement: float = 0.5
    #: A model fails when fewer than this fraction of the matches between its images agree.
    min_model_agreement: float = 0.5
    #: A model fails when fewer than this fraction of its images are verified (the rest are
    #: removed from a model that passes).
    min_verified_fraction: float = 0.5
    #: Pairs with fewer matches are not counted (their agreement is noise).
    min_pair_matches: int = 15
    #: A disagreeing pair is *strong* when it has at least this fraction of the matches of the
    #: strongest pair of each of its two images.  A right model is contradicted only by weak
    #: pairs (castle-P30's 153 wrong pairs have at most 86 matches, its images' strongest pairs
    #: ~2000); a model bent as a whole — a wrong focal length on a critical motion such as one
    #: straight flight line — is contradicted by strong pairs between neighbours, even where
    #: most matches still agree.  A model with a strong disagreeing pair fails.
    strong_pair_fraction: float = 0.5
    #: ... when the pair's matches still lie near the model's epipolar lines (median Sampson
    #: distance at most this, px): a bent model misses a strong pair by a few pixels (6–12 px
    #: on a strip with a wrong focal length), a wrong pair — repeated structure, a corrupted F —
    #: by tens to hundreds (55–380 px), and then it is the pair that is wrong, not the model.
    strong_pair_max_error_px: float = 20.0
    #: An image is *misfit* when the model explains its agreeing pairs' matches this many
    #: times worse than the pairs' own fundamental matrices do (match-weighted medians of the
    #: pairs' median Sampson distances).  A short run of consecutive images bent together
    #: keeps most of its pairs within the epipolar threshold — the bundle adjustment's filter
    #: removed the observations across the bend — but misses them by several times the
    #: noise: on castle-P30 three images 2–16° off fitted their pairs at 1.4–1.5 px where the
    #: pairs' own F's fit at 0.2–0.4 px (4.2–7.5×); in right models (ours and COLMAP's
    #: incremental mapper's on the four Strecha scenes and the 50- to 200-image surveys) no
    #: image exceeded 1.4×.  Misfit images are
    #: placed again by absolute pose, and removed when they are still misfit.
    max_image_misfit_ratio: float = 2.5
    #: ... and only when that median exceeds this (px): below it, the ratio of two tiny
    #: numbers (noise-free synthetic data) is not evidence.
    min_image_misfit_px: float = 0.5


@dataclass
class PairCheck:
    """One verified pair against the model."""

    image_id1: int
    image_id2: int
    num_matches: int
    #: Fraction of the matches within the epipolar threshold and in front of both cameras.
    agreement: float
    #: Fraction of the matches within the epipolar threshold (in front or not).
    epipolar_agreement: float
    #: Median Sampson distance of the matches to the model's geometry (px).
    median_error_px: float
    #: Median Sampson distance of the matches to the pair's own F (px; NaN without an F).
    median_error_own_F_px: float = float("nan")

    @property
    def twisted(self) -> bool:
        """The epipolar geometry fits but the points lie behind a camera: a turned pose."""
        return self.epipolar_agreement >= 0.5 and self.agreement < 0.5 * self.epipolar_agreement


@dataclass
class ImageCheck:
    """One image: how much of its pair evidence its placement contradicts."""

    image_id: int
    num_pairs: int
    num_matches: int
    #: Fraction of the image's matches (over its pairs) that lie in pairs that disagree.
    disagreement: float
    #: The image's pairs that disagree, strongest first (at most 5).
    worst_pairs: list[PairCheck] = field(default_factory=list)
    #: Match-weighted median, over the image's agreeing pairs that have an F, of the model's
    #: median Sampson distance (px); NaN without such a pair.
    median_error_px: float = float("nan")
    #: The same for those pairs' own fundamental matrices (px).
    median_error_own_F_px: float = float("nan")

    @property
    def misfit_ratio(self) -> float:
        """How many times worse the model explains the image's agreeing pairs than their own
        F's do (NaN when either is missing)."""
        if not (self.median_error_own_F_px > 0):
            return float("nan")
        return self.median_error_px / self.median_error_own_F_px


@dataclass
class VerificationResult:
    """A model checked against its pairs."""

    pairs: list[PairCheck]
    images: dict[int, ImageCheck]
    #: Fraction of all checked matches that agree (inlier-weighted over pairs).
    model_agreement: float
    #: Images in no verified triplet linked to the largest set (their placement is not
    #: supported by their pairs), most disagreeing first.
    failed_image_ids: list[int]
    #: Images of the model that were checked (those with a pose and a pair).
    num_images: int
    options: VerificationOptions
    #: Disagreeing pairs between verified images with at least ``strong_pair_fraction`` of the
    #: matches of the strongest pair of each of their images, whose matches the model misses
    #: by at most ``strong_pair_max_error_px`` (median): the signs of a bent model.
    strong_disagreeing_pairs: list[PairCheck] = field(default_factory=list)
    #: Verified images the model explains ``max_image_misfit_ratio`` times worse than their
    #: pairs' own F's do (a run of images bent together), worst first.
    misfit_image_ids: list[int] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        """No image failed or is misfit, no strong pair contradicts the model, and the model
        as a whole is supported by its pairs."""
        return (not self.failed_image_ids and not self.strong_disagreeing_pairs
                and not self.misfit_image_ids and self.model_supported)

    @property
    def model_supported(self) -> bool:
        """Most matches agree, and enough images are verified that removing the failed ones
        leaves a trustworthy model."""
        verified = self.num_images - len(self.failed_image_ids)
        return (self.model_agreement >= self.options.min_model_agreement
                and verified >= self.options.min_verified_fraction * self.num_images
                and verified >= 3)

    @property
    def suspect_image_ids(self) -> list[int]:
        """Failed images, misfit images, the images of strong disagreeing pairs, and verified
        ones whose pairs mostly disagree (most disagreeing first)."""
        strong = {i for c in self.strong_disagreeing_pairs for i in (c.image_id1, c.image_id2)}
        first = self.failed_image_ids + [i for i in self.misfit_image_ids
                                         if i not in self.failed_image_ids]
        extra = [i for i, im in self.images.items() if i not in first
                 and (im.disagreement > self.options.max_image_disagreement or i in strong)]
        return first + sorted(extra, key=lambda i: -self.images[i].disagreement)

    @property
    def disagreeing_pairs(self) -> list[PairCheck]:
        """Pairs that disagree, most matches first."""
        bad = [p for p in self.pairs if p.agreement < self.options.min_pair_agreement]
        return sorted(bad, key=lambda p: -p.num_matches)

    def describe(self, names: dict[int, str], max_items: int = 5) -> str:
        """One sentence for the log and the error message."""
        parts = [f"{100 * self.model_agreement:.0f} % of the matches between its images "
                 "agree with it"]
        if self.failed_image_ids:
            shown = ", ".join(
                f"{names.get(i, i)} ({100 * self.images[i].disagreement:.0f} % of its matches "
                "disagree)" for i in self.failed_image_ids[:max_items])
            more = len(self.failed_image_ids) - max_items
            parts.append(f"images no verified triplet supports: {shown}"
                         + (f" and {more} more" if more > 0 else ""))
        if self.misfit_image_ids:
            shown = ", ".join(
                f"{names.get(i, i)} ({self.images[i].median_error_px:.1f} px against "
                f"{self.images[i].median_error_own_F_px:.1f} px for its pairs' own F's)"
                for i in self.misfit_image_ids[:max_items])
            more = len(self.misfit_image_ids) - max_items
            parts.append("images whose pairs it explains far worse than their own two-view "
                         "geometries (bent): " + shown + (f" and {more} more" if more > 0
                                                           else ""))
        strong = self.strong_disagreeing_pairs[:max_items]
        if strong:
            parts.append("pairs as strong as their images' best that contradict it (the model "
                         "is bent as a whole, e.g. a wrong focal length): " + ", ".join(
                             f"{names.get(p.image_id1, p.image_id1)}–"
                             f"{names.get(p.image_id2, p.image_id2)} ({p.num_matches} matches, "
                             f"{100 * p.agreement:.0f} % agree)" for p in strong))
        bad = self.disagreeing_pairs[:max_items]
        if bad:
            parts.append("strongest disagreeing pairs: " + ", ".join(
                f"{names.get(p.image_id1, p.image_id1)}–{names.get(p.image_id2, p.image_id2)} "
                f"({p.num_matches} matches, {100 * p.agreement:.0f} % agree"
                + (", points behind a camera" if p.twisted else "") + ")" for p in bad))
        return "; ".join(parts)


def _camera_rays(rec, image_id: int, xy: np.ndarray) -> np.ndarray:
    """(m, 3) normalised rays (x, y, 1) of pixel points ``xy`` (m, 2) in ``image_id``'s camera
    (its distortion removed by pycolmap's own model)."""
    cam = rec.camera(rec.image(image_id).camera_id)
    ray = np.asarray(cam.cam_from_img(np.ascontiguousarray(xy, np.float64)), np.float64)
    return np.c_[ray.reshape(-1, 2), np.ones(len(xy))]


def pair_agreement(rec, pairs, keypoints: dict[int, np.ndarray], options: VerificationOptions
                   ) -> list[PairCheck]:
    """Each pair of ``pairs`` (objects with image_id1, image_id2, matches (m, 2)) whose two
    images have a pose in ``rec``, tested against the model's relative pose."""
    posed = {int(i) for i in rec.reg_image_ids()}
    pose, focal = {}, {}
    for i in posed:
        im = rec.image(i)
        cfw = im.cam_from_world()
        pose[i] = (cfw.rotation.matrix(), np.asarray(cfw.translation, np.float64))
        focal[i] = float(rec.camera(im.camera_id).mean_focal_length())
    use = [p for p in pairs if p.image_id1 in posed and p.image_id2 in posed
           and len(p.matches) >= options.min_pair_matches]
    if not use:
        return []
    # Every match of every pair in one batch: rays, the pair's relative pose per match.
    n = np.array([len(p.matches) for p in use])
    pair_of = np.repeat(np.arange(len(use)), n)
    x1 = [keypoints[p.image_id1][p.matches[:, 0], :2] for p in use]
    x2 = [keypoints[p.image_id2][p.matches[:, 1], :2] for p in use]
    r1 = np.concatenate([_camera_rays(rec, p.image_id1, x) for p, x in zip(use, x1)])
    r2 = np.concatenate([_camera_rays(rec, p.image_id2, x) for p, x in zip(use, x2)])
    R = np.empty((len(use), 3, 3))
    t = np.empty((len(use), 3))
    for k, p in enumerate(use):
        (R1, t1), (R2, t2) = pose[p.image_id1], pose[p.image_id2]
        R[k] = R2 @ R1.T
        t[k] = t2 - R[k] @ t1
    scale = np.linalg.norm(t, axis=1)
    t_unit = t / np.maximum(scale, 1e-300)[:, None]
    tx = np.zeros((len(use), 3, 3))
    tx[:, 0, 1], tx[:, 0, 2], tx[:, 1, 2] = -t_unit[:, 2], t_unit[:, 1], -t_unit[:, 0]
    tx -= np.transpose(tx, (0, 2, 1))
    E = tx @ R                                                          # (p, 3, 3)
    Em = E[pair_of]
    Ex1 = np.einsum("kij,kj->ki", Em, r1)                               # x2ᵀ E x1 = 0
    Etx2 = np.einsum("kji,kj->ki", Em, r2)
    num = np.einsum("ki,ki->k", r2, Ex1)
    den = Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2
    f = np.array([0.5 * (focal[p.image_id1] + focal[p.image_id2]) for p in use])[pair_of]
    with np.errstate(divide="ignore", invalid="ignore"):
        err_px = np.abs(num) / np.sqrt(den) * f
    del Em  # (m, 3, 3): freed before the pairs' own F's need as much (_own_F_errors)
    # Depths of the midpoint triangulation: d1 R r1 + t = d2 r2 (least squares in d1, d2).
    a = np.einsum("kij,kj->ki", R[pair_of], r1)
    b = r2
    tt = t_unit[pair_of]
    aa, bb, ab = (a * a).sum(1), (b * b).sum(1), (a * b).sum(1)
    at, bt = (a * tt).sum(1), (b * tt).sum(1)
    det = aa * bb - ab ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        d1 = (ab * bt - bb * at) / det
        d2 = (aa * bt - ab * at) / det
    epi = np.isfinite(err_px) & (err_px <= options.max_epipolar_error_px)
    front = (d1 > 0) & (d2 > 0)
    ok = epi & front
    counts = np.bincount(pair_of, minlength=len(use)).astype(float)
    agree = np.bincount(pair_of, weights=ok, minlength=len(use)) / counts
    agree_epi = np.bincount(pair_of, weights=epi, minlength=len(use)) / counts
    # pair_of is sorted (the matches are concatenated pair by pair): slices are the pairs.
    bounds = np.r_[0, np.cumsum(n)]
    own = _own_F_errors(use, np.concatenate(x1), np.concatenate(x2), pair_of)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # all-NaN slices: NaN
        med = [float(np.nanmedian(err_px[bounds[k]:bounds[k + 1]])) for k in range(len(use))]
        med_own = [float(np.nanmedian(own[bounds[k]:bounds[k + 1]])) for k in range(len(use))]
    no_baseline = scale <= 1e-12 * max(float(np.max(scale)), 1.0)
    return [PairCheck(p.image_id1, p.image_id2, int(n[k]),
                      float(agree[k]) if not no_baseline[k] else 1.0,
                      float(agree_epi[k]) if not no_baseline[k] else 1.0, med[k], med_own[k])
            for k, p in enumerate(use)]


def _own_F_errors(use, x1: np.ndarray, x2: np.ndarray, pair_of: np.ndarray) -> np.ndarray:
    """(m,) Sampson distance (px) of every match ``x1`` ↔ ``x2`` (m, 2) to its pair's own F
    (``x2ᵀ F x1 = 0``, COLMAP's convention); NaN for pairs without an F."""
    F = np.full((len(use), 3, 3), np.nan)
    for k, p in enumerate(use):
        Fk = getattr(p, "F", None)
        if Fk is not None:
            F[k] = Fk
    Fm = F[pair_of]
    h1 = np.c_[x1, np.ones(len(x1))]
    h2 = np.c_[x2, np.ones(len(x2))]
    Fx1 = np.einsum("kij,kj->ki", Fm, h1)
    Ftx2 = np.einsum("kji,kj->ki", Fm, h2)
    num = np.einsum("ki,ki->k", h2, Fx1)
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.abs(num) / np.sqrt(den)


def verify_model(rec, pairs, keypoints: dict[int, np.ndarray],
                 options: VerificationOptions | None = None) -> VerificationResult:
    """Check ``rec`` (pycolmap.Reconstruction) against its verified ``pairs``."""
    options = options or VerificationOptions()
    checks = pair_agreement(rec, pairs, keypoints, options)
    images: dict[int, ImageCheck] = {}
    by_image: dict[int, list[PairCheck]] = {}
    for c in checks:
        by_image.setdefault(c.image_id1, []).append(c)
        by_image.setdefault(c.image_id2, []).append(c)
    for i, cs in by_image.items():
        total = sum(c.num_matches for c in cs)
        bad = sorted((c for c in cs if c.agreement < options.min_pair_agreement),
                     key=lambda c: -c.num_matches)
        # (both medians over the same pairs: the agreeing ones with an F and a finite error)
        good = [c for c in cs if c.agreement >= options.min_pair_agreement
                and np.isfinite(c.median_error_px) and np.isfinite(c.median_error_own_F_px)]
        w = np.array([c.num_matches for c in good], np.float64)
        images[i] = ImageCheck(i, len(cs), total,
                               sum(c.num_matches for c in bad) / max(total, 1), bad[:5],
                               _weighted_median([c.median_error_px for c in good], w),
                               _weighted_median([c.median_error_own_F_px for c in good], w))
    agreeing = [c for c in checks if c.agreement >= options.min_pair_agreement]
    verified = verified_images([(c.image_id1, c.image_id2) for c in agreeing])
    if not verified and agreeing:  # no verified triplet at all: start from the strongest pair
        best = max(agreeing, key=lambda c: c.num_matches)
        verified = {best.image_id1, best.image_id2}
    verified = _grow(verified, by_image, options.min_pair_agreement)
    failed = sorted((i for i in images if i not in verified),
                    key=lambda i: -images[i].disagreement)
    total = sum(c.num_matches for c in checks)
    agreed = sum(c.num_matches * c.agreement for c in checks)
    strongest = {i: max(c.num_matches for c in cs) for i, cs in by_image.items()}
    # (a pair with a failed image is explained by that image: it is re-placed or removed)
    failed_set = set(failed)
    strong = sorted((c for c in checks if c.agreement < options.min_pair_agreement
                     and c.image_id1 not in failed_set and c.image_id2 not in failed_set
                     and c.median_error_px <= options.strong_pair_max_error_px
                     and c.num_matches >= options.strong_pair_fraction
                     * min(strongest[c.image_id1], strongest[c.image_id2])),
                    key=lambda c: -c.num_matches)
    misfit = sorted((i for i in verified if i in images
                     and images[i].median_error_px > options.min_image_misfit_px
                     and images[i].misfit_ratio > options.max_image_misfit_ratio),
                    key=lambda i: -images[i].misfit_ratio)
    return VerificationResult(checks, images, agreed / total if total else 0.0, failed,
                              len(images), options, strong, misfit)


def _weighted_median(values: list[float], weights: np.ndarray) -> float:
    """The median of ``values`` (k,) weighted by ``weights`` (k,), NaNs left out; NaN when
    nothing is left."""
    v = np.asarray(values, np.float64)
    ok = np.isfinite(v)
    if not ok.any():
        return float("nan")
    v, w = v[ok], np.asarray(weights, np.float64)[ok]
    order = np.argsort(v)
    cw = np.cumsum(w[order])
    return float(v[order][np.searchsorted(cw, 0.5 * cw[-1])])


def _grow(verified: set[int], by_image: dict[int, list[PairCheck]], min_agreement: float
          ) -> set[int]:
    """Add, until none is left, each image whose pairs with the verified images mostly agree
    (inlier-weighted) and include at least one agreeing pair: an image a sparse view graph
    leaves out of every triplet but that its pairs support."""
    verified = set(verified)
    changed = True
    while changed:
        changed = False
        for i, cs in by_image.items():
            if i in verified:
                continue
            links = [c for c in cs if (c.image_id2 if c.image_id1 == i else c.image_id1)
                     in verified]
            good = sum(c.num_matches for c in links if c.agreement >= min_agreement)
            if good > 0 and good >= 0.5 * sum(c.num_matches for c in links):
                verified.add(i)
                changed = True
    return verified


def verified_images(edges: list[tuple[int, int]]) -> set[int]:
    """The images of the largest set of triangles of ``edges`` linked through shared edges.

    Triangles are enumerated from the sparse adjacency (common neighbours of each edge's two
    images); each triangle unites its three edges, and the edge groups are the connected
    components (scipy.sparse.csgraph) of that union.  The largest group by images wins.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    if not edges:
        return set()
    ids = np.unique(np.asarray(edges).ravel())
    e = np.searchsorted(ids, np.sort(np.asarray(edges), axis=1))
    e = np.unique(e, axis=0)
    n, m = len(ids), len(e)
    edge_index = {(int(i), int(j)): k for k, (i, j) in enumerate(e)}
    nbrs = sp.csr_matrix((np.ones(m), (e[:, 0], e[:, 1])), shape=(n, n))
    nbrs = (nbrs + nbrs.T).tocsr()
    links = []
    for k, (i, j) in enumerate(e):
        common = np.intersect1d(nbrs.indices[nbrs.indptr[i]:nbrs.indptr[i + 1]],
                                nbrs.indices[nbrs.indptr[j]:nbrs.indptr[j + 1]],
                                assume_unique=True)
        common = common[common > j]  # each triangle once, from its first edge (i < j < c)
        for c in common.tolist():
            links.append((k, edge_index[int(i), c]))
            links.append((k, edge_index[int(j), c]))
    if not links:
        return set()
    a = np.asarray(links)
    graph = sp.csr_matrix((np.ones(len(a)), (a[:, 0], a[:, 1])), shape=(m, m))
    in_triangle = np.zeros(m, bool)
    in_triangle[a.ravel()] = True
    _, label = connected_components(graph, directed=False)
    best, best_size = set(), 0
    for lab in np.unique(label[in_triangle]):
        imgs = set(ids[e[label == lab].ravel()].tolist())
        if len(imgs) > best_size:
            best, best_size = imgs, len(imgs)
    return {int(i) for i in best}
