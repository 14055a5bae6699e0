"""The report's HTML page, and :func:`write_report`, which writes it with its figures.

``report_dir/report.html`` and the PNG figures of :mod:`.figures` are assembled in a temporary
folder beside ``report_dir`` and renamed into place, so a report is complete or absent.
"""

from __future__ import annotations

import datetime as _dt
import html
import logging
import os
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import UserError
from ..estimators.self_calibration import start_text
from ..io.model_writer import folder_mode, publish_folder
from ..log import logger
from ..scene.camera import mean_focal_length
from . import figures as _figures
from .figures import FigureEntry, FigureSkipped, require_matplotlib
from .reading import (
    cluster_worker_notes,
    image_name,
    image_names,
    images_not_placed,
    model_statistics,
    verification_status,
)

if TYPE_CHECKING:  # (the results import no report)
    from ..controllers.results import MapperResult, ModelResult
    from ..processors.model_repair import VerificationStage
    from ..processors.verification import VerificationResult

REPORT_NAME = "report.html"
#: At most this many contradicting pairs are listed per model in the HTML.
MAX_PAIRS_LISTED = 10

# ---------------------------------------------------------------------------------------------
# HTML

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
    names = image_names(result)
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
        rows = [[str(j), _e(start_text(c.method) + (" (largest consistent block)" if c.block
                                                     else "")),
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
    out.append("<p>Self-calibration (the metric upgrade of the projective cameras, before any "
               f"bundle adjustment): refined from {_e(start_text(sc.method or 'unnamed'))}; "
               + ("its calibration constraints fit" if sc.reliable else
                  "<b>not reliable</b> (its calibration constraints did not fit, or points lay "
                  "behind the cameras)")
               + f"; focal length per database camera, in camera order, {_e(focal)} px (the "
               "table above has the refined ones)"
               + (f"; {len(sc.alternatives)} alternative upgrade(s)" if sc.alternatives else "")
               + ".</p>")
    return out


def _html(result: MapperResult, figures: list[FigureEntry]) -> str:
    from .. import __version__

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
                     verification_status(m)])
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
    if efns.pairs:
        body.append(f"<p>EFNS: {_e(efns.refined)} of {_e(efns.pairs)} pairs "
                    f"refined, {_e(efns.fallback)} kept COLMAP's F.</p>")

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
                           [[_e(image_name(result, i)), str(i), _e(why)]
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
    names = {f for _, _, f, _ in _figures.FIGURES} | {REPORT_NAME}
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
        for key, title, filename, draw in _figures.FIGURES:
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
