"""The clusters of a partitioned component, reconstructed in parallel worker processes.

The clusters (processors.partition) are independent problems of a few dozen images, each too
small to keep several cores busy (its projective BA, upgrade candidates and metric BAs are
small), so the cores are used by running clusters side by side.  Each worker is a fresh
interpreter, ``python -m gpsfm_colmap.controllers.cluster_pool JOB``, not a ``multiprocessing``
child: forking a process whose numba/OpenMP and BLAS threads have started is unsafe, and the
spawn and forkserver methods import the caller's main module again (a user's script without
an ``if __name__ == "__main__"`` guard would run its mapping twice).

Protocol: the parent pickles the job (database data, tracks, view graph, F's, the private
database copy's path) once; each worker loads it, then reads task lines ``k TASK`` from stdin
(``TASK``: a pickle of the cluster's image ids and options), reconstructs cluster ``k`` with
the mapper's own ``reconstruct_cluster``, writes ``OUT/k.pkl`` (the ModelResult without its
pycolmap objects, which do not pickle) and ``OUT/k/`` (its reconstruction, COLMAP binary) and
answers ``k ok`` (or ``k error ...``) on stdout.  A worker that dies costs its cluster only:
its images are left to the merge's absolute-pose registration, like a cluster that failed.
"""

from __future__ import annotations

import logging
import os
import pickle
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..log import logger


@dataclass
class ClusterJob:
    """What every cluster of one component needs (pickled once for the workers)."""

    data: Any  #: DatabaseData
    tracks: Any  #: Tracks
    graph: Any  #: ViewGraph of the component
    F: dict
    database_copy: Path | None
    down_weighted: frozenset
    n_clusters: int
    threads: int = 1  #: threads of each worker (numba, BLAS, Ceres)
    log_level: int = logging.INFO


@dataclass
class ClusterTask:
    k: int
    image_ids: np.ndarray
    options: Any  #: MapperOptions


@dataclass
class ClusterOutcome:
    model: Any = None  #: ModelResult | None
    times: dict = field(default_factory=dict)
    error: str = ""


def _strip(m: Any, folder: Path) -> Any:
    """``m`` with its reconstruction written to ``folder`` and detached (pycolmap objects do
    not pickle)."""
    folder.mkdir(parents=True, exist_ok=True)
    m.reconstruction.write_binary(str(folder))
    m.reconstruction = None
    if m.metric is not None:
        m.metric.reconstruction = None
    if m.upgrade is not None:
        m.upgrade.core_reconstruction = None
    return m


def _restore(m: Any, folder: Path) -> Any:
    import pycolmap

    rec = pycolmap.Reconstruction(str(folder))
    m.reconstruction = rec
    if m.metric is not None:
        m.metric.reconstruction = rec
    return m


class ClusterPool:
    """``n`` worker processes for the clusters of one component; a context manager."""

    def __init__(self, n: int, job: ClusterJob) -> None:
        self.n, self.job = n, job
        self._tmp = tempfile.TemporaryDirectory(prefix="gpsfm_clusters_",
                                                ignore_cleanup_errors=True)
        self.dir = Path(self._tmp.name)
        with open(self.dir / "job.pkl", "wb") as f:
            pickle.dump(job, f, protocol=pickle.HIGHEST_PROTOCOL)
        env = dict(os.environ)
        for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                  "NUMBA_NUM_THREADS"):
            env[k] = str(job.threads)
        # (the package as the parent imported it, also when it runs from a source tree)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join([root] + ([env["PYTHONPATH"]]
                                                      if env.get("PYTHONPATH") else []))
        self.procs = [subprocess.Popen(
            [sys.executable, "-m", "gpsfm_colmap.controllers.cluster_pool",
             str(self.dir / "job.pkl")], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            text=True, env=env, bufsize=1) for _ in range(n)]

    def __enter__(self) -> "ClusterPool":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    p.stdin.close()
                except OSError:
                    pass
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self._tmp.cleanup()

    def run(self, tasks: list[ClusterTask], on_done=None) -> dict[int, ClusterOutcome]:
        """Every task on the first free worker; ``on_done(k, outcome)`` as each finishes.
        Returns k -> outcome (a cluster whose worker died or failed has ``error`` set)."""
        import selectors

        todo = list(tasks)
        busy: dict[int, int] = {}  # worker -> k
        out: dict[int, ClusterOutcome] = {}
        sel = selectors.DefaultSelector()
        for w, p in enumerate(self.procs):
            sel.register(p.stdout, selectors.EVENT_READ, w)

        def give(w: int) -> None:
            if not todo:
                return
            t = todo.pop(0)
            path = self.dir / f"task{t.k}.pkl"
            with open(path, "wb") as f:
                pickle.dump(t, f, protocol=pickle.HIGHEST_PROTOCOL)
            try:
                self.procs[w].stdin.write(f"{t.k} {path}\n")
                self.procs[w].stdin.flush()
                busy[w] = t.k
            except OSError:  # the worker is gone: the task goes to another one
                todo.insert(0, t)

        for w in range(len(self.procs)):
            give(w)
        while busy:
            for key, _ in sel.select():
                w = key.data
                line = self.procs[w].stdout.readline()
                k = busy.pop(w, None)
                if not line:  # the worker died
                    sel.unregister(key.fileobj)
                    if k is not None:
                        out[k] = ClusterOutcome(error=f"its worker process ended (exit "
                                                      f"{self.procs[w].wait()})")
                        if on_done:
                            on_done(k, out[k])
                    continue
                k_done, _, status = line.strip().partition(" ")
                k = int(k_done)
                if status == "ok":
                    with open(self.dir / f"{k}.pkl", "rb") as f:
                        o = pickle.load(f)
                    if o.model is not None:
                        o.model = _restore(o.model, self.dir / str(k))
                else:
                    o = ClusterOutcome(error=status)
                out[k] = o
                if on_done:
                    on_done(k, o)
                give(w)
        for t in todo:  # every worker died
            out[t.k] = ClusterOutcome(error="no worker process left")
        return out


def _worker(job_path: str) -> int:
    import dataclasses

    from ..log import StageTimer, quiet_pycolmap
    from .mapper import _with_threads, reconstruct_cluster

    with open(job_path, "rb") as f:
        job: ClusterJob = pickle.load(f)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(
        f"[%(asctime)s %(levelname)s] [worker {os.getpid()}] %(message)s", "%H:%M:%S"))
    logger.handlers[:] = [handler]
    logger.setLevel(job.log_level)
    logger.propagate = False
    out_dir = Path(job_path).parent
    with quiet_pycolmap():
        for line in sys.stdin:
            k_text, _, task_path = line.strip().partition(" ")
            k = int(k_text)
            try:
                with open(task_path, "rb") as f:
                    task: ClusterTask = pickle.load(f)
                timer = StageTimer()
                options = _with_threads(dataclasses.replace(task.options,
                                                            num_threads=job.threads))
                m = reconstruct_cluster(task.k, task.image_ids, job.n_clusters, job.data,
                                        job.tracks, job.graph, job.F, options, timer,
                                        job.database_copy, job.down_weighted)
                if m is not None:
                    m = _strip(m, out_dir / str(k))
                with open(out_dir / f"{k}.pkl", "wb") as f:
                    pickle.dump(ClusterOutcome(m, timer.times), f,
                                protocol=pickle.HIGHEST_PROTOCOL)
                status = "ok"
            except Exception as e:  # reported by the parent, which goes on without it
                status = f"error {type(e).__name__}: {e}".replace("\n", " ")
            sys.stdout.write(f"{k} {status}\n")
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    # (the package's module, not this __main__ copy: what the worker pickles must name
    # gpsfm_colmap.controllers.cluster_pool's classes)
    from gpsfm_colmap.controllers.cluster_pool import _worker as _package_worker

    sys.exit(_package_worker(sys.argv[1]))
