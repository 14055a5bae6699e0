"""Command line: ``gpsfm-colmap {inspect,mapper,demo}`` (``python -m gpsfm_colmap`` too).

Exit codes: 0 done; 2 a user's mistake (a :class:`~gpsfm_colmap.errors.UserError`: one sentence
on stderr naming the problem and the fix); 3 a model failed verification (it disagrees with
the verified pairs it came from: the models that passed were written, it was not unless
``--write_unverified 1``); 130 Ctrl-C (SIGINT), 143 SIGTERM, 129 SIGHUP — one
line, the database untouched, no partial model and no temporary folder left; 1 an internal error
(a bug): one line, and the traceback with ``--log_level debug``.  See docs/reliability.md.
"""

from __future__ import annotations

# Only the standard library and the package's light modules here: the console script imports this
# module before main() can catch Ctrl-C, so numpy, scipy and pycolmap are imported inside main().
import argparse
import difflib
import logging
import os
import re
import sys
import time
import traceback
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .errors import Interrupted, UnverifiedModelError, UserError
from .log import logger
from .signals import signals_deferred, termination_signals_raise

PROG = "gpsfm-colmap"
_NUMBER = re.compile(r"^-\.?\d")  # a negative number is a value, not a flag


class _ArgumentParser(argparse.ArgumentParser):
    """argparse that exits with code 2 and one line ``gpsfm-colmap COMMAND: error: ...``.

    No abbreviated flags (``--output`` is not ``--output_path``), and a flag it does not know is
    named first, with the nearest known flag, before any complaint about a missing one.
    """

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)
        self._error_prog = self.prog

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self._error_prog}: error: {message}\n")
        raise SystemExit(2)

    def parse_known_args(self, args=None, namespace=None):  # type: ignore[override]
        args = list(sys.argv[1:] if args is None else args)
        self._check_flags(args)
        return super().parse_known_args(args, namespace)

    def _check_flags(self, args: list[str]) -> None:
        commands: dict[str, argparse.ArgumentParser] = {}
        for a in self._actions:
            if isinstance(a, argparse._SubParsersAction):
                commands.update(a.choices)
        self._error_prog = self.prog
        known = set(self._option_string_actions)
        unknown = []
        for tok in args:
            if tok == "--":
                break
            if tok in commands:  # the subcommand's parser checks the rest
                self._error_prog = f"{self.prog} {tok}"
                break
            if commands and not tok.startswith("-"):  # a mistyped command, named first
                near = difflib.get_close_matches(tok, list(commands), n=1, cutoff=0.6)
                self.error(f"unknown command {tok!r}" + (f" (did you mean {near[0]}?)" if near
                                                         else "")
                           + f"; the commands: {', '.join(commands)}")
            if tok.startswith("-") and not _NUMBER.match(tok):
                name = tok.split("=", 1)[0]
                if name not in known:
                    unknown.append(name)
        if unknown:
            flags = sorted(f for f in known if f.startswith("--"))
            parts = []
            for name in unknown:
                near = difflib.get_close_matches(name, flags, n=1, cutoff=0.6)
                parts.append(name + (f" (did you mean {near[0]}?)" if near else ""))
            self.error(f"unrecognized argument{'s' if len(parts) > 1 else ''} "
                       f"{', '.join(parts)}")


def _formatter(prog: str) -> argparse.HelpFormatter:
    return argparse.ArgumentDefaultsHelpFormatter(prog, max_help_position=40)


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--log_level", default="info", choices=["debug", "info", "warning", "error"],
        help="how much to log on stderr",
    )
    p.add_argument("--quiet", action="store_true", help="log warnings and errors only")


def _add_lock_timeout(p: argparse.ArgumentParser) -> None:
    p.add_argument("--database_lock_timeout", type=float, default=30.0,
                   help="seconds to wait while another program (COLMAP) holds a write lock on "
                        "the database")


def _setup_logging(args: argparse.Namespace) -> None:
    level = logging.WARNING if args.quiet else getattr(logging, args.log_level.upper())
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("[%(asctime)s %(levelname)s] %(message)s", "%H:%M:%S"))
    logger.handlers[:] = [handler]
    logger.setLevel(level)
    logger.propagate = False


def _histogram_line(lengths) -> str:
    """``2:n2 3:n3 ...`` of the track lengths (a numpy int array)."""
    import numpy as np

    if lengths.size == 0:
        return "-"
    top = int(lengths.max())
    counts = np.bincount(lengths, minlength=top + 1)
    parts = [f"{k}:{counts[k]}" for k in range(2, min(top, 10) + 1) if counts[k]]
    if top > 10:
        parts.append(f">10:{int(counts[11:].sum())}")
    return " ".join(parts)


# --------------------------------------------------------------------------------------------
# The mapper's command-line options: flag -> MapperOptions field (a dotted path), help text.


def add_mapper_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per entry of ``_CLI_OPTIONS``, its default from ``MapperOptions()``."""
    from .controllers.mapper import MapperOptions

    default = MapperOptions()
    for flag, path, help_text in _CLI_OPTIONS:
        value = _get(default, path)
        if isinstance(value, bool):
            # COLMAP's form `--flag 1` / `--flag 0`; a bare `--flag` means 1
            parser.add_argument(f"--{flag}", type=_parse_bool, default=int(value),
                                nargs="?", const=1, metavar="{0,1}", help=help_text)
        else:
            parser.add_argument(f"--{flag}", type=type(value), default=value, help=help_text)
    parser.add_argument("--report_path", default=None,
                        help="write a diagnostics report (report.html with figures) here")


def mapper_options_from_args(args: argparse.Namespace):
    """The ``MapperOptions`` the parsed flags ask for (validated)."""
    from .controllers.mapper import MapperOptions

    opts = MapperOptions()
    for flag, path, _ in _CLI_OPTIONS:
        if hasattr(args, flag):
            value = getattr(args, flag)
            _set(opts, path, bool(value) if isinstance(_get(opts, path), bool) else value)
    opts.validate()
    return opts


def _parse_bool(s: str) -> bool:
    v = s.strip().lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected 0 or 1, got {s!r}")


def _get(obj: Any, path: str) -> Any:
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _set(obj: Any, path: str, value: Any) -> None:
    *head, last = path.split(".")
    for part in head:
        obj = getattr(obj, part)
    setattr(obj, last, value)


_CLI_OPTIONS: list[tuple[str, str, str]] = [
    ("min_num_inliers", "read.min_num_inliers", "pairs with fewer inlier matches are not used"),
    ("use_efns", "use_efns", "re-estimate each pair's F by maximum likelihood (EFNS)"),
    ("efns_outlier_sigmas", "efns.outlier_sigmas",
     "EFNS drops matches farther than this many robust sigmas from its F (0: keeps all)"),
    ("min_model_size", "min_model_size", "smallest component (images) to reconstruct"),
    ("min_centre_spread", "min_centre_spread",
     "drop models whose camera centres are collinear (spread below this) unless a focal prior "
     "fixes the metric upgrade"),
    ("core_tracks_per_image", "core_tracks_per_image",
     "the projective stage uses each image's this many longest tracks (0: all)"),
    ("min_collinearity", "projective.cover.min_collinearity",
     "triplets with a smaller collinearity score l_k are not used (the paper's delta1)"),
    ("admm_max_iterations", "projective.admm.max_iterations", "most ADMM iterations"),
    ("refine_focal_length", "metric_ba.refine_focal_length", "metric BA refines focal lengths"),
    ("refine_principal_point", "metric_ba.refine_principal_point",
     "metric BA refines the principal points always (0: only where the images tell them, "
     "below)"),
    ("principal_point_min_images", "metric_ba.principal_point_min_images",
     "free the principal points when every camera of a model has this many images, COLMAP's "
     "default principal point, and the images tell it (a likelihood-ratio test; 0: never)"),
    ("refine_extra_params", "metric_ba.refine_extra_params",
     "metric BA refines the distortion parameters of the database's camera model"),
    ("filter_max_reproj_error", "metric_ba.filter_max_reproj_error",
     "observations with a larger reprojection error (px) are removed"),
    ("filter_min_tri_angle", "metric_ba.filter_min_tri_angle",
     "points with a smaller triangulation angle (degrees) are removed"),
    ("register_images", "register_images",
     "place images no triplet reached (or the metric BA removed) by absolute pose"),
    ("register_min_inliers", "register_min_inliers",
     "inliers an absolute pose needs to place an image"),
    ("clean_view_graph", "clean_view_graph",
     "judge verified pairs by the triplets through them (repeated structure) and down-weight "
     "the suspects in the triplet cover and ADMM"),
    ("suspect_weight", "suspect_weight",
     "weight of a suspect pair in the triplet cover and ADMM, times its inlier count"),
    ("planar_weight", "planar_weight",
     "weight of a planar(-or-panoramic) pair in the triplet cover and ADMM, times its inliers"),
    ("leaf_max_num_images", "partition.leaf_max_num_images",
     "cut a component into overlapping clusters owning at most this many images each, "
     "reconstructed alone and merged (0: one projective frame)"),
    ("image_overlap", "partition.image_overlap",
     "images each cluster shares with its neighbours (the merge aligns by them)"),
    ("calibrate_once", "calibrate_once",
     "calibrate a partitioned component once: the first cluster self-calibrates, the others "
     "are upgraded with its cameras, or with the focal-length priors where every camera has "
     "one (0: every cluster self-calibrates)"),
    ("calibrated_planar_pairs", "calibrated_pairs.enabled",
     "a cluster whose frame the decided calibration does not explain is built again with its "
     "planar pairs' F from their essential matrix"),
    ("remove_suspect_pairs", "remove_suspect_pairs",
     "remove the suspect pairs everywhere (tracks and BA too) instead of down-weighting them"),
    ("verify", "verify",
     "check each model against its verified pairs; re-place or remove images they contradict"),
    ("verify_max_epipolar_error", "verification.max_epipolar_error_px",
     "in verification, a match agrees with the model within this epipolar distance (px)"),
    ("write_unverified", "write_unverified",
     "also write models that fail verification (the exit status is non-zero either way)"),
    ("overwrite", "overwrite", "replace models already in the output folder"),
    ("write_projective", "write_projective", "also write projective_cameras.txt per model"),
    ("binary", "binary", "write binary (1) or text (0) models"),
    ("seed", "seed", "random seed"),
    ("num_threads", "num_threads", "threads (-1: all cores)"),
    ("cluster_workers", "cluster_workers",
     "worker processes (a local Dask cluster) for a partitioned component's clusters "
     "(0: one per thread; 1: none)"),
    ("cluster_timeout_s", "cluster_timeout_s",
     "a cluster whose worker has not answered within this many seconds is given up "
     "(0: no limit)"),
    ("scheduler_address", "scheduler_address",
     "run a partitioned component's clusters on this running Dask scheduler "
     "(tcp://HOST:PORT) instead of a local Dask cluster"),
]


def cmd_inspect(args: argparse.Namespace) -> int:
    from .controllers.front_end import nothing_to_map
    from .controllers.options import MapperOptions
    from .io.database import check_lock_timeout, read_database
    from .processors.pair_filter import filter_pairs
    from .scene.tracks import build_tracks
    from .scene.view_graph import ViewGraph

    # The mapper's read, pair filter and tracks with its default options (front_end.read_stage
    # without its refusals: an empty database is shown, not refused), before EFNS.
    options = MapperOptions()
    options.read.lock_timeout_s = check_lock_timeout(args.database_lock_timeout)
    t0 = time.perf_counter()
    data = filter_pairs(read_database(args.database_path, options.read), options.pair_filter)
    t_read = time.perf_counter() - t0
    tracks = build_tracks(data.keypoints, data.pairs, options.tracks)
    graph = ViewGraph.from_pairs(data.pairs)
    comps = graph.components()
    t_all = time.perf_counter() - t0

    out = []
    out.append(f"Database: {data.path} (COLMAP {data.schema} schema)")
    out.append(f"Images: {len(data.images)}  (with keypoints: {len(data.keypoints)}, "
               f"keypoints: {sum(k.shape[0] for k in data.keypoints.values())})")
    out.append(f"Cameras: {len(data.cameras)}")
    for cam in data.cameras.values():
        n_img = sum(1 for im in data.images.values() if im.camera_id == cam.camera_id)
        prior = "yes" if cam.has_prior_focal_length else "no"
        params = " ".join(f"{v:g}" for v in cam.params)
        out.append(f"  camera {cam.camera_id}: {cam.model} {cam.width}x{cam.height}, "
                   f"focal prior: {prior}, params [{params}], images: {n_img}")
    out.append(f"Verified pairs: {data.num_verified_pairs}")
    for name, n in sorted(data.config_counts.items(), key=lambda kv: -kv[1]):
        out.append(f"  {name}: {n}")
    out.append(f"Usable pairs: {len(data.pairs)}")
    n_excl = sum(data.excluded.values())
    out.append(f"Excluded pairs: {n_excl}")
    for reason, n in sorted(data.excluded.items(), key=lambda kv: -kv[1]):
        out.append(f"  {reason}: {n}")
    if data.problems:
        out.append("Damaged content skipped:")
        for reason, n in sorted(data.problems.items(), key=lambda kv: -kv[1]):
            out.append(f"  {reason}: {n}")
    lengths = tracks.lengths
    mean_len = float(lengths.mean()) if lengths.size else 0.0
    out.append(f"Tracks: {tracks.n_tracks}  (observations: {tracks.n_obs}, "
               f"mean length: {mean_len:.2f})")
    out.append(f"  length histogram: {_histogram_line(lengths)}")
    out.append(f"  matches not united (they would put a track twice in one image): "
               f"{tracks.num_refused_unions}")
    out.append(f"View graph: {graph.n_images} images in {len(comps)} component(s); "
               f"sizes: {' '.join(str(c.size) for c in comps) or '-'}")
    unmatched = sorted(set(data.images) - set(graph.image_ids.tolist()))
    if unmatched:
        names = ", ".join(data.images[i].name for i in unmatched[:10])
        more = f" (+{len(unmatched) - 10} more)" if len(unmatched) > 10 else ""
        out.append(f"Images in no usable pair: {len(unmatched)}: {names}{more}")
    out.append(f"Read in {t_read:.3f} s, tracks and view graph in {t_all - t_read:.3f} s")
    why = nothing_to_map(data)
    if why:  # (the mapper's refusal, as a hint: inspect shows the database all the same)
        out.append(f"Nothing to map: {why}")
    print("\n".join(out))
    return 0


def cmd_view_graph_check(args: argparse.Namespace) -> int:
    from .controllers.view_graph_check import run_view_graph_check

    res = run_view_graph_check(args.database_path, args.output_database_path,
                               lock_timeout_s=args.database_lock_timeout)
    names = res.image_names
    out = []
    for s in res.suspects + res.kept_for_connectivity:
        out.append(f"{names.get(s.image_id1, s.image_id1)} {names.get(s.image_id2, s.image_id2)}"
                   f"  inliers {s.num_inliers}  score {s.score:.2f}  {s.reason}")
    written = f"; wrote {args.output_database_path}" if args.output_database_path else ""
    out.append(f"{res.num_suspects} suspect pair(s) of {res.num_pairs} "
               f"({res.num_judged} judged in {res.num_triplets} triplets, "
               f"{len(res.kept_for_connectivity)} more kept for connectivity) "
               f"in {res.seconds:.1f} s{written}")
    print("\n".join(out))
    return 0


def _remove_if_empty(folder: Path) -> None:
    try:
        folder.rmdir()  # only succeeds on an empty folder
    except OSError:
        pass


def cmd_mapper(args: argparse.Namespace) -> int:
    from .controllers.mapper import reconstruct
    from .io.database import check_lock_timeout

    options = mapper_options_from_args(args)
    timeout = check_lock_timeout(args.database_lock_timeout)
    options.read.lock_timeout_s = timeout
    out = Path(args.output_path)
    try:
        created = not out.exists()
    except OSError:  # the writer reports it
        created = False
    try:
        reconstruct(
            args.database_path,
            image_path=args.image_path,
            output_path=args.output_path,
            options=options,
            report_path=getattr(args, "report_path", None),
        )
    except BaseException:
        if created:  # leave the file system as it was: no empty output folder of ours
            _remove_if_empty(out)
        raise
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .controllers.demo import run_demo

    run_demo(output_path=args.output_path, num_images=args.num_images, seed=args.seed)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _ArgumentParser(
        prog=PROG,
        description="Global projective structure-from-motion for COLMAP databases.",
        formatter_class=_formatter,
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"gpsfm-colmap {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_ArgumentParser)

    p = sub.add_parser("inspect", help="summarise a COLMAP database before mapping",
                       formatter_class=_formatter)
    p.add_argument("--database_path", required=True, help="COLMAP database (read only)")
    _add_lock_timeout(p)
    _add_common(p)
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("view_graph_check",
                       help="find verified pairs that are wrong but self-consistent (repeated "
                            "structure); optionally write a cleaned copy of the database",
                       formatter_class=_formatter)
    p.add_argument("--database_path", required=True, help="COLMAP database (read only)")
    p.add_argument("--output_database_path", default=None,
                   help="write a copy of the database without the suspect pairs' "
                        "two_view_geometries rows (raw matches kept: COLMAP's mappers only use "
                        "two_view_geometries); never the input")
    _add_lock_timeout(p)
    _add_common(p)
    p.set_defaults(func=cmd_view_graph_check)

    p = sub.add_parser("mapper", help="reconstruct a COLMAP sparse model from a database",
                       formatter_class=_formatter)
    p.add_argument("--database_path", required=True, help="COLMAP database (read only)")
    p.add_argument("--image_path", default=None,
                   help="folder of the images (they colour the points; it must exist if given)")
    p.add_argument("--output_path", required=True,
                   help="folder for the models: OUT/0, OUT/1, ... (created if missing)")
    _add_lock_timeout(p)
    add_mapper_arguments(p)
    _add_common(p)
    p.set_defaults(func=cmd_mapper)

    p = sub.add_parser("demo", help="make a synthetic scene, reconstruct it and print accuracy",
                       formatter_class=_formatter)
    p.add_argument("--output_path", default=None,
                   help="folder for the demo's database and model (default: a temporary folder)")
    p.add_argument("--num_images", type=int, default=24, help="images in the synthetic scene")
    p.add_argument("--seed", type=int, default=0, help="random seed of the synthetic scene")
    _add_common(p)
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The console entry point: returns the exit code (see the module's docstring)."""
    try:
        # The first thing: Ctrl-C (or SIGTERM) while the heavy modules import is acted on once
        # they have, as a clean exit 130 (143) instead of a traceback from inside an import.
        with termination_signals_raise(), signals_deferred(None):
            parser = build_parser()
            args = parser.parse_args(argv)
    except Interrupted as e:
        print(f"{PROG}: terminated by {e.signame}; nothing was written.", file=sys.stderr)
        return 128 + e.signum
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; nothing was written.", file=sys.stderr)
        return 130
    return _run(parser, args)


def _run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if not getattr(args, "command", None):
        parser.print_help()
        return 0
    _setup_logging(args)
    prog = f"{PROG} {args.command}"
    untouched = ("the database was not changed and no partial model was left"
                 if args.command == "mapper" else "nothing was written")
    try:
        with termination_signals_raise(), warnings.catch_warnings():
            if not logger.isEnabledFor(logging.DEBUG):
                # numpy's overflow/invalid-value notes on damaged data are not for the user
                warnings.simplefilter("ignore", RuntimeWarning)
            return int(args.func(args) or 0)
    except UserError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except UnverifiedModelError as e:  # the verified models were written; this one is wrong
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 3
    except Interrupted as e:
        print(f"{prog}: terminated by {e.signame}; {untouched}.", file=sys.stderr)
        return 128 + e.signum
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; {untouched}.", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `gpsfm-colmap inspect ... | head`: the reader has all it wanted
        try:
            sys.stdout = open(os.devnull, "w")  # no second error when Python flushes stdout
        except OSError:
            pass
        return 0
    except Exception as e:  # a bug: one line for the user, the traceback on request
        if logger.isEnabledFor(logging.DEBUG):
            traceback.print_exc(file=sys.stderr)
        detail = str(e).strip().splitlines()[0] if str(e).strip() else ""
        print(f"{prog}: internal error ({type(e).__name__}{': ' + detail if detail else ''}); "
              "this is a bug: please report it with the output of --log_level debug.",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
