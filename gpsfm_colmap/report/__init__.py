"""Diagnostics report of a mapper run (``report.html`` with PNG figures), and the run summary.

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
note in the HTML.  :func:`log_summary` logs the run's summary (per model, per stage, the images
not placed) at the end of a run.

matplotlib is an optional extra (``pip install 'gpsfm-colmap[report]'``); it is imported only
by the figures, lazily, and drawn with the Agg canvas directly (no pyplot, no global backend
state).

The modules:

=================  ==========================================================================
``reading.py``     what the figures, the HTML and the summary read from the result
``figures.py``     the figures (a)-(f) and :data:`~.figures.FIGURES`, the list that is drawn
``html.py``        the HTML page, :func:`prepare_report_path` and :func:`write_report`
``summary.py``     :func:`log_summary`, the run summary
=================  ==========================================================================

:func:`write_report` looks the figures up as ``figures.FIGURES`` when it runs: to draw other
figures, patch ``gpsfm_colmap.report.figures.FIGURES``, not this package's name.
"""

from __future__ import annotations

from .figures import (
    FIGURES,
    MAX_LABELLED_IMAGES,
    MAX_POINTS_DRAWN,
    MAX_TOP_DOWN_PANELS,
    MAX_VERIFICATION_PANELS,
    FigureEntry,
    FigureFunction,
    FigureSkipped,
    plot_admm_convergence,
    plot_efns,
    plot_reprojection_errors,
    plot_top_down,
    plot_verification,
    plot_view_graph,
    require_matplotlib,
)
from .html import MAX_PAIRS_LISTED, REPORT_NAME, prepare_report_path, write_report
from .reading import (
    cluster_worker_notes,
    images_not_placed,
    metric_reprojection_errors,
    model_statistics,
    projective_parts,
)
from .summary import log_summary

__all__ = [
    "FIGURES",
    "MAX_LABELLED_IMAGES",
    "MAX_PAIRS_LISTED",
    "MAX_POINTS_DRAWN",
    "MAX_TOP_DOWN_PANELS",
    "MAX_VERIFICATION_PANELS",
    "REPORT_NAME",
    "FigureEntry",
    "FigureFunction",
    "FigureSkipped",
    "cluster_worker_notes",
    "images_not_placed",
    "log_summary",
    "metric_reprojection_errors",
    "model_statistics",
    "plot_admm_convergence",
    "plot_efns",
    "plot_reprojection_errors",
    "plot_top_down",
    "plot_verification",
    "plot_view_graph",
    "prepare_report_path",
    "projective_parts",
    "require_matplotlib",
    "write_report",
]
