"""What the benchmarks share: the paths, a child-process runner, a wrapper of pycolmap's mappers.

The scripts in this folder import it as a sibling (``from _common import ...``: Python puts a
script's own folder on ``sys.path``); the package itself is installed (``pip install -e .``).

* :func:`run_child`: a command in its own process group, with a timeout, its output to a log;
  wall time, exit status and the peak resident memory of that child (``/usr/bin/time``'s
  ``%M`` where there is one);
* :func:`pycolmap_mapper`: ``pycolmap.incremental_mapping`` or ``global_mapping`` with the
  options the benchmarks vary (threads, the principal point), in this process;
  :func:`pycolmap_mapper_command` the command that runs it in a child of its own (this file
  run as a script: it prints ``MAPPER_SECONDS`` and ``MAPPER_MODELS`` lines);
* :class:`DaskWorkers` (gpsfm_colmap.evaluation.dask_nodes): ``dask scheduler`` and ``n``
  single-threaded ``dask worker`` processes on 127.0.0.1, each seeing none of the driver's
  files; their peak memory when they end.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from gpsfm_colmap.evaluation import shared_data
from gpsfm_colmap.evaluation.dask_nodes import DaskWorkers  # noqa: F401  (re-exported)

#: The repository, and the shared data: ``$GPSFM_SHARED_DATA``, else ``../shared/data`` beside
#: the repository (as the tests find it).
REPO = Path(__file__).resolve().parents[2]
SHARED_DATA = shared_data(REPO)

#: The pycolmap mappers :func:`pycolmap_mapper` runs.
PYCOLMAP_MAPPERS = ("incremental", "global")

_TIME = Path("/usr/bin/time")


def run_child(cmd: list[str], log: Path, timeout_s: float | None = None,
              env: dict | None = None) -> dict:
    """Run ``cmd`` with stdout+stderr to ``log``; wall time, exit code and that child's peak RSS.

    Returns ``seconds``, ``exit`` (the exit status; -N when a signal N ended it), ``maxrss_MB``
    (nan when it could not be measured) and ``timed_out``.  The child runs in its own process
    group, so that a timeout (``timeout_s``; None: none) ends it and everything it started.

    The peak RSS comes from ``/usr/bin/time`` where there is one: Linux carries a process's
    ru_maxrss across fork + exec, so wait4 on a child of this (big) process reports at least
    this process's own size; time's own child starts from a small process.
    """
    log = Path(log)
    rss_file = log.with_name(log.stem + ".rss")
    timed = _TIME.exists()
    if timed:
        cmd = [str(_TIME), "-o", str(rss_file), "-f", "%M"] + list(cmd)
    with open(log, "w") as f:
        t0 = time.perf_counter()
        # its own process group: a timeout ends the child too, not only /usr/bin/time
        p = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env,
                             start_new_session=True)
        killed = []

        def _kill():
            killed.append(True)
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except OSError:
                pass

        timer = threading.Timer(timeout_s, _kill) if timeout_s is not None else None
        if timer is not None:
            timer.start()
        try:
            _, status, ru = os.wait4(p.pid, 0)
        finally:
            if timer is not None:
                timer.cancel()
        seconds = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    p.returncode = code  # reaped here; Popen must not wait again
    maxrss_kb = float(ru.ru_maxrss)
    if timed:
        try:  # time writes "Command exited with non-zero status N" first when it fails
            maxrss_kb = float(rss_file.read_text().split()[-1])
        except (OSError, ValueError, IndexError):
            maxrss_kb = float("nan")
    return {"seconds": seconds, "exit": code, "maxrss_MB": maxrss_kb / 1024.0,
            "timed_out": bool(killed)}


def pycolmap_mapper(name: str, database: str | Path, image_path: str | Path,
                    output_path: str | Path, num_threads: int = 0,
                    refine_principal_point: bool = False) -> dict:
    """``pycolmap.incremental_mapping`` (``name`` "incremental") or ``global_mapping``
    ("global") on ``database``, writing to ``output_path``; returns its models {k: rec}.

    pycolmap's default options, but ``num_threads`` (> 0; 0: pycolmap's default) and, for the
    incremental mapper, ``ba_refine_principal_point`` when ``refine_principal_point``.
    """
    import pycolmap

    if name == "incremental":
        opt = pycolmap.IncrementalPipelineOptions()
        if refine_principal_point:
            opt.ba_refine_principal_point = True
        if num_threads > 0:
            opt.num_threads = num_threads
        return pycolmap.incremental_mapping(str(database), str(image_path), str(output_path),
                                            opt)
    if name == "global":
        if refine_principal_point:
            raise ValueError("refine_principal_point: only for the incremental mapper")
        opt = pycolmap.GlobalPipelineOptions()
        if num_threads > 0:
            opt.num_threads = num_threads
        return pycolmap.global_mapping(str(database), str(image_path), str(output_path), opt)
    raise ValueError(f"unknown pycolmap mapper {name!r}; expected one of {PYCOLMAP_MAPPERS}")


def pycolmap_mapper_command(name: str, database: str | Path, image_path: str | Path,
                            output_path: str | Path, num_threads: int = 0) -> list[str]:
    """The command that runs :func:`pycolmap_mapper` in a child process (for
    :func:`run_child`): it writes every model to ``output_path/<k>`` and prints
    ``MAPPER_SECONDS <s>`` (the mapper's own time) and ``MAPPER_MODELS k:registered ...``."""
    return [sys.executable, str(Path(__file__).resolve()), name, str(database), str(image_path),
            str(output_path), str(num_threads)]


def _pycolmap_child(argv: list[str]) -> int:
    """argv = mapper, database, image folder, output folder, threads (0: pycolmap's default)."""
    import pycolmap

    name, db, images, out, threads = argv
    pycolmap.logging.minloglevel = 2
    t0 = time.perf_counter()
    models = pycolmap_mapper(name, db, images, out, num_threads=int(threads))
    t = time.perf_counter() - t0
    for k, rec in models.items():  # both write out/k already; make sure every model is there
        d = Path(out) / str(k)
        d.mkdir(parents=True, exist_ok=True)
        rec.write(str(d))
    print(f"MAPPER_SECONDS {t:.6f}")
    print("MAPPER_MODELS " + " ".join(f"{k}:{r.num_reg_images()}" for k, r in models.items()))
    return 0


if __name__ == "__main__":
    sys.exit(_pycolmap_child(sys.argv[1:]))
