"""The diagnostics report, on the real mapper's result for a small synthetic database."""

from __future__ import annotations

import dataclasses
import re
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("matplotlib")
pycolmap = pytest.importorskip("pycolmap")

from gpsfm_colmap import report  # noqa: E402
from gpsfm_colmap.controllers.demo import make_demo_database  # noqa: E402
from gpsfm_colmap.controllers.mapper import MapperOptions, run_mapper  # noqa: E402
from gpsfm_colmap.controllers.results import EFNSSummary  # noqa: E402
from gpsfm_colmap.errors import UserError  # noqa: E402
from gpsfm_colmap.processors.model_repair import VerificationStage  # noqa: E402
from gpsfm_colmap.processors.upgrade_choice import UpgradeCandidate  # noqa: E402
from gpsfm_colmap.processors.verification import verify_model  # noqa: E402

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
FIGURE_FILES = ["admm_convergence.png", "view_graph.png", "reprojection_error.png",
                "top_down.png", "efns.png", "verification.png"]


@pytest.fixture(scope="module")
def demo_db(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("report_db") / "database.db"
    make_demo_database(path, num_images=8, num_points=300, seed=0)
    return path


@pytest.fixture
def result(demo_db):
    """A fresh MapperResult (about a second): tests change it in place."""
    r = run_mapper(demo_db)
    assert len(r.models) == 1 and r.models[0].reconstruction.num_reg_images() == 8
    assert r.models[0].verified and r.models[0].verification is not None
    return r


def _synthetic_reconstruction(tmp_path: Path, n_images: int = 8) -> pycolmap.Reconstruction:
    db = pycolmap.Database.open(str(tmp_path / "synthetic.db"))
    opt = pycolmap.SyntheticDatasetOptions()
    opt.num_rigs = 1
    opt.num_cameras_per_rig = 1
    opt.num_frames_per_rig = n_images
    opt.num_points3D = 200
    rec = pycolmap.synthesize_dataset(opt, db)
    db.close()
    # Some reprojection error, so the metric histogram has a spread.
    rng = np.random.default_rng(0)
    for p in rec.points3D.values():
        p.xyz = p.xyz + rng.normal(scale=0.01, size=3)
    rec.update_point_3d_errors()
    return rec


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)
                                / np.linalg.norm(axis)).as_matrix()


def _pose(rec, image_id):
    p = rec.image(image_id).cam_from_world()
    return p.rotation.matrix(), np.asarray(p.translation)


def _set_pose(rec, image_id, R, t):
    im = rec.image(image_id)
    rec.frame(im.frame_id).set_cam_from_world(
        im.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(R), np.asarray(t, float)))


def _twist(rec) -> tuple[int, int]:
    """Turn the second camera 180° about its baseline with the first (as in
    test_verification): their pair keeps its epipolar geometry, its points go behind a camera,
    and the turned camera's other pairs disagree.  Returns (first, turned) image ids."""
    a, b = sorted(rec.reg_image_ids())[:2]
    (Ra, ta), (Rb, tb) = _pose(rec, a), _pose(rec, b)
    ca, cb = -Ra.T @ ta, -Rb.T @ tb
    Rb2 = Rb @ _rot(cb - ca, 180).T
    _set_pose(rec, b, Rb2, -Rb2 @ cb)
    return a, b


def _only(monkeypatch, *keys: str) -> None:
    """Draw only these figures (the others take seconds and the test does not look at them).

    Patched where write_report looks them up: ``report.figures.FIGURES``."""
    monkeypatch.setattr(report.figures, "FIGURES",
                        [f for f in report.figures.FIGURES if f[0] in keys])


def _referenced_images(html_path: Path) -> list[Path]:
    text = html_path.read_text(encoding="utf-8")
    return [html_path.parent / src for src in re.findall(r'<img src="([^"]+)"', text)]


def _assert_png(path: Path, min_size: tuple[int, int] = (300, 300)) -> None:
    """A PNG that decodes, of a figure's size (not an empty canvas)."""
    from matplotlib.image import imread

    assert path.is_file(), path
    assert path.read_bytes()[:8] == PNG_SIGNATURE, path
    img = imread(path)
    assert img.shape[0] >= min_size[1] and img.shape[1] >= min_size[0], img.shape
    assert np.ptp(img[..., :3]) > 0.5, path  # something is drawn on it


def _section(text: str, heading: str) -> str:
    """The HTML from ``<h2>heading`` to the next ``<h2>``."""
    start = text.index(f"<h2>{heading}")
    end = text.find("<h2>", start + 4)
    return text[start:end if end >= 0 else len(text)]


def _caption(text: str, filename: str) -> str:
    m = re.search(rf'<img src="{re.escape(filename)}"[^>]*><figcaption>(.*?)</figcaption>',
                  text, re.S)
    assert m, filename
    return m.group(1)


def test_report_has_every_figure(result, tmp_path):
    out = report.write_report(result, tmp_path / "rep")
    assert out == tmp_path / "rep" / "report.html" and out.is_file()
    imgs = _referenced_images(out)
    assert sorted(p.name for p in imgs) == sorted(FIGURE_FILES)
    for p in imgs:
        _assert_png(p)
    text = out.read_text(encoding="utf-8")
    assert "Not drawn" not in text
    # The summary table, with the verification status.
    rec = result.models[0].reconstruction
    assert f"{rec.num_reg_images()} / {len(result.data.images)}" in text
    assert f"<td>{rec.num_points3D()}</td>" in text
    assert "<td>verified</td>" in text and "FAILED" not in text
    assert "EFNS fundamental matrices" in text
    assert str(result.data.path) in text
    assert "Every image is in a model." in text
    verification = _section(text, "Verification")
    assert "Verification: <b>verified</b>" in verification
    from gpsfm_colmap.estimators.self_calibration import start_text

    method = result.models[0].self_calibration.method
    assert "refined from " + start_text(method) in verification
    assert method not in verification  # in words, not its name (focal_grid:2588px)
    assert "No pair contradicts the model" in _caption(text, "view_graph.png")
    assert "0 of 28 pairs contradict the model" in _caption(text, "verification.png")
    # Written beside and renamed: no temporary folder is left behind.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rep"]


def test_failed_verification_names_the_image_and_the_pairs(result, tmp_path):
    m = result.models[0]
    a, b = _twist(m.reconstruction)
    v = verify_model(m.reconstruction, result.data.pairs, result.data.keypoints,
                     m.verification.final.options)
    assert not v.passed and v.failed_image_ids == [b]
    twisted = [p for p in v.disagreeing_pairs if p.twisted]
    assert [{p.image_id1, p.image_id2} for p in twisted] == [{a, b}]
    m.verification = VerificationStage(v, v)  # as the mapper leaves a model it cannot repair
    assert not m.verified
    out = report.write_report(result, tmp_path / "rep")
    text = out.read_text(encoding="utf-8")
    names = {i: im.name for i, im in result.data.images.items()}
    assert "<td>FAILED</td>" in _section(text, "Models")
    verification = _section(text, "Verification")
    assert "Verification: <b>FAILED</b>" in verification
    assert f"1 image(s) fail: {names[b]}." in verification
    # the image table: the failed image with its share of contradicting matches
    row = re.search(rf"<tr><td class=\"l\">{re.escape(names[b])}</td>.*?</tr>", verification)
    assert row and "no verified triplet supports it" in row.group(0)
    assert f"{100 * v.images[b].disagreement:.0f} %" in row.group(0)
    # the strongest contradicting pairs, the twisted one marked
    pair_rows = re.findall(r"<tr><td class=\"l\">([^<]+)</td><td class=\"l\">([^<]+)</td>"
                           r"<td>(\d+)</td>.*?</tr>", verification.split("Strongest pairs")[1])
    assert len(pair_rows) == len(v.disagreeing_pairs) == 7
    assert all(names[b] in (n1, n2) for n1, n2, _ in pair_rows)
    assert verification.count("points behind a camera") == 1
    # the figures say it too
    _assert_png(out.parent / "verification.png")
    assert "FAILED verification" in _caption(text, "verification.png")
    assert "7 of 28 pairs contradict the model" in _caption(text, "verification.png")
    caption = _caption(text, "view_graph.png")
    assert "the 7 pair(s) that contradict the model" in caption
    assert "the 1 image(s) that fail the verification" in caption


def test_repaired_images_and_upgrade_candidates(result, tmp_path):
    m = result.models[0]
    rec = m.reconstruction
    good = verify_model(rec, result.data.pairs, result.data.keypoints)
    bad_id = sorted(rec.reg_image_ids())[3]
    R, t = _pose(rec, bad_id)
    _set_pose(rec, bad_id, _rot([0, 1, 0], 25) @ R, t)
    first = verify_model(rec, result.data.pairs, result.data.keypoints)
    assert first.failed_image_ids == [bad_id] and good.passed
    _set_pose(rec, bad_id, R, t)  # placed again by absolute pose: back where it belongs
    m.verification = VerificationStage(first, good, replaced_image_ids=[bad_id])
    m.upgrade = dataclasses.replace(
        m.upgrade, candidates=[UpgradeCandidate("linear_adq", 40, 2400),
                               UpgradeCandidate("focal_grid:1339px", 2300, 2400)],
        chosen=1, core_observations=2400)
    m.self_calibration = dataclasses.replace(m.self_calibration, reliable=False)
    out = report.write_report(result, tmp_path / "rep")
    text = out.read_text(encoding="utf-8")
    verification = _section(text, "Verification")
    name = result.data.images[bad_id].name
    assert "Verification: <b>verified</b>" in verification
    row = re.search(rf"<tr><td class=\"l\">{re.escape(name)}</td>.*?</tr>", verification)
    assert row and "placed again by absolute pose" in row.group(0)
    assert "Before the repair (first check)" in verification
    assert ("the linear estimate of the absolute dual quadric" in verification
            and "40 / 2400" in verification)
    assert re.search(r"a focal-length guess of 1339 px</td><td>2300 / 2400</td><td>96 %</td>"
                     r"<td>chosen",
                     verification)
    assert "<b>not reliable</b>" in verification
    _assert_png(out.parent / "verification.png")
    assert "first check, before the images that failed it" in _caption(text, "verification.png")


def test_missing_data_is_skipped_with_a_note(demo_db, tmp_path):
    result = run_mapper(demo_db, MapperOptions(use_efns=False, verify=False))
    m = result.models[0]
    assert m.verification is None and m.verified
    m.projective.admm_history = {k: [] for k in m.projective.admm_history}
    out = report.write_report(result, tmp_path / "rep")
    names = sorted(p.name for p in _referenced_images(out))
    assert names == ["reprojection_error.png", "top_down.png", "view_graph.png"]
    text = out.read_text(encoding="utf-8")
    assert text.count("Not drawn") == 3
    assert "EFNS was not run" in text
    assert "no model was verified (verification off: --verify 0)" in text
    assert "<td>not checked</td>" in text
    assert "The model was not verified" in _caption(text, "view_graph.png")


def test_images_not_placed_is_complete(result, tmp_path, monkeypatch):
    m = result.models[0]
    rec = m.reconstruction
    by_ba, missing, by_verification = sorted(rec.reg_image_ids())[:3]
    for i in (by_ba, missing, by_verification):
        rec.deregister_frame(rec.images[i].frame_id)
    m.metric.deregistered_image_ids = [by_ba]
    m.verification.removed_image_ids = [by_verification]
    result.unplaced = {}  # the mapper forgot the reasons: the report still lists the images
    reasons = report.images_not_placed(result)
    assert set(reasons) == {by_ba, missing, by_verification}
    assert "metric bundle adjustment" in reasons[by_ba]
    assert "no reason recorded" in reasons[missing]
    assert "verified pairs contradict" in reasons[by_verification]
    _only(monkeypatch, "view_graph")
    text = report.write_report(result, tmp_path / "rep").read_text(encoding="utf-8")
    assert "Images not placed (3)" in text
    assert "removed from the model" in _section(text, "Verification")


def test_result_without_models(result, tmp_path):
    result = dataclasses.replace(result, models=[])
    out = report.write_report(result, tmp_path / "rep")
    assert sorted(p.name for p in _referenced_images(out)) == ["efns.png", "view_graph.png"]
    text = out.read_text(encoding="utf-8")
    assert text.count("Not drawn") == 4
    assert "No model was reconstructed." in text and "<h2>Verification" not in text


def test_metric_reprojection_errors_match_pycolmap(tmp_path):
    rec = _synthetic_reconstruction(tmp_path)
    err = report.metric_reprojection_errors(rec)
    assert err.size == rec.compute_num_observations()
    # pycolmap's Point3D.error is the mean error of the point's track.
    expected = sum(p.error * p.track.length() for p in rec.points3D.values())
    assert err.sum() == pytest.approx(expected, rel=1e-6)
    assert err.mean() > 0.1  # the perturbation above is visible


def test_earlier_report_is_replaced_but_other_files_are_refused(result, tmp_path, monkeypatch):
    _only(monkeypatch, "efns")
    efns = result.efns
    result.efns = EFNSSummary()  # a run without EFNS
    rep = tmp_path / "rep"
    report.write_report(result, rep)
    assert not (rep / "efns.png").exists()
    result.efns = efns
    report.write_report(result, rep)
    assert (rep / "efns.png").is_file()
    other = tmp_path / "models"
    other.mkdir()
    (other / "cameras.bin").write_bytes(b"x")
    with pytest.raises(UserError, match="already holds other files"):
        report.write_report(result, other)
    assert sorted(p.name for p in other.iterdir()) == ["cameras.bin"]
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(UserError, match="is a file"):
        report.write_report(result, tmp_path / "a_file")
    monkeypatch.chdir(rep)
    with pytest.raises(UserError, match="current folder"):
        report.write_report(result, ".")
    assert (rep / "efns.png").is_file()


def test_interrupted_report_leaves_nothing(result, tmp_path, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    _only(monkeypatch, "view_graph", "top_down")  # interrupted after one figure is written
    figures = list(report.figures.FIGURES)
    figures[-1] = ("top_down", "t", "top_down.png", interrupted)
    monkeypatch.setattr(report.figures, "FIGURES", figures)
    with pytest.raises(KeyboardInterrupt):
        report.write_report(result, tmp_path / "rep")
    assert list(tmp_path.iterdir()) == []


def test_a_broken_figure_does_not_lose_the_report(result, tmp_path, monkeypatch):
    def broken(result, Figure, path):
        path.write_bytes(b"half")
        raise ValueError("boom")

    _only(monkeypatch, "admm", "efns")
    figures = list(report.figures.FIGURES)
    figures[0] = ("admm", "ADMM", "admm_convergence.png", broken)
    monkeypatch.setattr(report.figures, "FIGURES", figures)
    out = report.write_report(result, tmp_path / "rep")
    assert "admm_convergence.png" not in [p.name for p in _referenced_images(out)]
    assert not (out.parent / "admm_convergence.png").exists()
    assert "ValueError: boom" in out.read_text(encoding="utf-8")


def test_missing_matplotlib_is_a_user_error(tmp_path, monkeypatch):
    # A None entry in sys.modules makes any import of it raise ImportError.
    for name in ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(UserError, match=r"pip install 'gpsfm-colmap\[report\]'"):
        report.write_report(SimpleNamespace(models=[]), tmp_path / "rep")
    assert not (tmp_path / "rep").exists()


def test_mapper_cli_writes_the_report(tmp_path):
    """End to end on a small synthetic database: `gpsfm-colmap mapper ... --report_path R`."""
    from gpsfm_colmap.cli import main

    db = tmp_path / "database.db"
    make_demo_database(db, num_images=8, num_points=300, seed=0)
    rc = main(["mapper", "--database_path", str(db), "--output_path", str(tmp_path / "sparse"),
               "--report_path", str(tmp_path / "R"), "--quiet"])
    assert rc == 0
    html_path = tmp_path / "R" / "report.html"
    imgs = _referenced_images(html_path)
    assert sorted(p.name for p in imgs) == sorted(FIGURE_FILES)
    for p in imgs:
        assert p.read_bytes()[:8] == PNG_SIGNATURE, p
    assert "Verification: <b>verified</b>" in html_path.read_text(encoding="utf-8")


def test_the_package_exports_what_callers_use():
    """report/ is figures, HTML and the run summary; the package keeps the names callers import,
    and FIGURES is the list write_report draws (looked up in report.figures)."""
    for name in ("log_summary", "write_report", "require_matplotlib", "prepare_report_path",
                 "images_not_placed", "metric_reprojection_errors", "model_statistics",
                 "projective_parts", "cluster_worker_notes", "FigureSkipped", "REPORT_NAME"):
        assert hasattr(report, name), name
    assert report.FIGURES is report.figures.FIGURES
    assert [f[0] for f in report.FIGURES] == ["admm", "view_graph", "reprojection", "top_down",
                                              "efns", "verification"]
    assert report.write_report.__module__ == "gpsfm_colmap.report.html"
    assert report.log_summary.__module__ == "gpsfm_colmap.report.summary"


def test_the_summary_gives_one_focal_length_a_camera():
    """Equal focal lengths of two cameras are two entries (as in the report's table), sorted;
    past a dozen cameras their range and median."""
    from gpsfm_colmap.report.summary import focal_lengths_text

    assert focal_lengths_text([1000.04]) == "focal length 1000.0 px"
    assert focal_lengths_text([1200.0, 1000.0, 1200.0]) == \
        "focal lengths 1000.0, 1200.0, 1200.0 px (3 cameras)"
    many = [1000.0 + k for k in range(13)]
    assert focal_lengths_text(many) == \
        "focal lengths 1000.0-1012.0 px, median 1006.0 px (13 cameras)"


def test_a_few_gross_errors_do_not_squash_the_histogram():
    """1 % of the observations 300 px off (outliers the projective BA's loss ignores): the x
    axis still shows the inliers' spread, the outliers in its last bin."""
    from gpsfm_colmap.report.figures import histogram_top

    rng = np.random.default_rng(0)
    err = np.abs(rng.normal(0.0, 0.5, 10_000))
    assert histogram_top(err) == pytest.approx(np.percentile(err, 99.5))  # no outliers: as before
    err[:100] = 300.0
    top = histogram_top(err)
    assert 1.0 < top < 10.0 and np.mean(err <= top) > 0.98


def test_admm_at_its_cap_is_said_and_explained(demo_db, tmp_path, monkeypatch, caplog):
    """ADMM that stops at its iteration cap is said at INFO level (not only at DEBUG), and the
    report's figure says so and how to read it, rather than looking like a failure; a run
    whose ADMM converged says neither."""
    import dataclasses
    import logging

    from gpsfm_colmap.controllers.projective import ProjectiveOptions

    _only(monkeypatch, "admm")
    o = MapperOptions()
    capped = dataclasses.replace(o, projective=dataclasses.replace(
        o.projective, admm=dataclasses.replace(o.projective.admm, max_iterations=25)))
    with caplog.at_level(logging.INFO, logger="gpsfm_colmap"):
        result = run_mapper(demo_db, capped)
    assert "ADMM stopped at its 25-iteration cap" in caplog.text
    assert not result.models[0].projective.admm_converged
    report.write_report(result, tmp_path / "capped")
    caption = _caption((tmp_path / "capped" / "report.html").read_text(encoding="utf-8"),
                       "admm_convergence.png")
    assert "(stopped at the iteration cap)" in caption and "is not a failure" in caption
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="gpsfm_colmap"):
        result = run_mapper(demo_db)
    assert result.models[0].projective.admm_converged
    assert "ADMM stopped" not in caplog.text
    report.write_report(result, tmp_path / "converged")
    caption = _caption((tmp_path / "converged" / "report.html").read_text(encoding="utf-8"),
                       "admm_convergence.png")
    assert "iteration cap" not in caption
    assert ProjectiveOptions().admm.max_iterations == 1000
