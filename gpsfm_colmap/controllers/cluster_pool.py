"""The clusters of a partitioned component, reconstructed in parallel worker processes on this
machine (a controllers.cluster_executor.ClusterExecutor).

The clusters (processors.partition) are independent problems of a few dozen images, each too
small to keep several cores busy (its projective BA, upgrade candidates and metric BAs are
small), so the cores are used by running clusters side by side.  Each worker is a fresh
interpreter, ``python -m gpsfm_colmap.controllers.cluster_worker JOB``, not a ``multiprocessing``
child: forking a process whose numba/OpenMP and BLAS threads have started is unsafe, and the
spawn and forkserver methods import the caller's main module again (a user's script without
an ``if __name__ == "__main__"`` guard would run its mapping twice).

Protocol: the parent pickles the job (database data, tracks, view graph, F's, the options, the
private database copy's path) once; each worker loads it, then reads task lines ``k TASK`` from
stdin (``TASK``: a pickle of the cluster's image ids and decision), reconstructs cluster ``k``
with the mapper's own ``reconstruct_cluster`` (controllers.cluster_worker), writes
``OUT/k.pkl`` (the ModelResult without its pycolmap objects, which do not pickle) and ``OUT/k/``
(its reconstruction, COLMAP binary) and answers ``k ok`` (or ``k error ...``) on stdout.  A
worker that dies costs its cluster only: its images are left to the merge's absolute-pose
registration, like a cluster that failed.

The tasks handed out while the parent still reconstructs the first cluster (``start``) wait,
after their projective reconstruction, for its decision (principal points, calibration):
the line ``pp DECISION`` (a pickle of the decision, or ``-`` for none), which the parent sends
(``decide``) when the first cluster is done.  A worker whose cluster ended before it asked
skips the line.  So the workers' start-up and those clusters' projective reconstructions
overlap the first cluster, and every cluster's model is the one it would have had with the
decision in its options from the start (the stages before the upgrade do not use it).
A task's time limit counts from its hand-over, or for a waiting one from the decision.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import re
import site
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from ..log import logger
from .cluster_executor import (
    ClusterJob,
    ClusterOutcome,
    ClusterTask,
    attach_reconstruction,
    detach_reconstruction,
)


def strip_model(m: Any, folder: Path) -> Any:
    """``m`` with its reconstruction written to ``folder`` and detached (pycolmap objects do
    not pickle)."""
    folder.mkdir(parents=True, exist_ok=True)
    m.reconstruction.write_binary(str(folder))
    return detach_reconstruction(m)


def restore_model(m: Any, folder: Path) -> Any:
    import pycolmap

    return attach_reconstruction(m, pycolmap.Reconstruction(str(folder)))


#: A worker's answer on its protocol pipe.
_ANSWER = re.compile(r"^(\d+) (ok|error .*)$")


class ClusterPool:
    """``n`` worker processes for the clusters of one component; a context manager.  Raises
    OSError (or pickle's errors) when the job cannot be written or a worker not started;
    nothing is left running then."""

    def __init__(self, n: int, job: ClusterJob) -> None:
        self.n, self.job = n, job
        self.workers, self.threads = n, job.threads
        self.procs: list[subprocess.Popen] = []
        self._busy: dict[int, int] = {}  # worker -> k of the task it holds
        self._started: dict[int, float] = {}  # worker -> when its task was handed over
        self._awaiting: set[int] = set()  # workers whose task waits for the decision
        self._tmp = tempfile.TemporaryDirectory(prefix="gpsfm_clusters_",
                                                ignore_cleanup_errors=True)
        self.dir = Path(self._tmp.name)
        try:
            with open(self.dir / "job.pkl", "wb") as f:
                pickle.dump(job, f, protocol=pickle.HIGHEST_PROTOCOL)
            env = dict(os.environ)
            for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                      "NUMBA_NUM_THREADS"):
                env[k] = str(job.threads)
            # The package the parent imported, also from a source tree (an installed one is
            # on the worker's path already); the workers run in the pool's folder, so that a
            # module in the caller's working directory cannot shadow one of theirs.
            root = str(Path(__file__).resolve().parents[2])
            if root not in site.getsitepackages() + [site.getusersitepackages()]:
                env["PYTHONPATH"] = os.pathsep.join(
                    [root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
            for _ in range(n):
                self.procs.append(subprocess.Popen(
                    [sys.executable, "-m", "gpsfm_colmap.controllers.cluster_worker",
                     str(self.dir / "job.pkl")], stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE, text=True, env=env, bufsize=1, cwd=self.dir))
        except BaseException:
            self.close(kill=True)
            raise

    def __enter__(self) -> "ClusterPool":
        return self

    def __exit__(self, exc_type, *exc: object) -> None:
        self.close(kill=exc_type is not None)

    def close(self, kill: bool = False) -> None:
        """End the workers (at once with ``kill``: the run is being abandoned) and remove
        the pool's folder."""
        for p in self.procs:
            if kill and p.poll() is None:
                p.kill()
            try:
                p.stdin.close()
            except OSError:
                pass
        deadline = time.monotonic() + 10.0
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            if p.stdout is not None:
                p.stdout.close()
        self._tmp.cleanup()

    def _send(self, w: int, line: str) -> bool:
        """One protocol line to worker ``w``; False when it is gone."""
        try:
            self.procs[w].stdin.write(line + "\n")
            self.procs[w].stdin.flush()
            return True
        except (OSError, ValueError):  # (ValueError: its pipe was closed)
            return False

    def _give(self, w: int, todo: list[ClusterTask], awaiting: bool = False) -> None:
        """The next task of ``todo`` to the idle worker ``w`` (back to ``todo`` when it is
        gone: another worker takes it); ``awaiting``: it waits for ``decide`` (only
        ``start``'s tasks do: a task ``run`` hands out has its decision in its options)."""
        if not todo:
            return
        t = dataclasses.replace(todo.pop(0), await_decision=awaiting)
        path = self.dir / f"task{t.k}.pkl"
        with open(path, "wb") as f:
            pickle.dump(t, f, protocol=pickle.HIGHEST_PROTOCOL)
        if self._send(w, f"{t.k} {path}"):
            self._busy[w] = t.k
            self._started[w] = time.monotonic()
            if awaiting:
                self._awaiting.add(w)
        else:
            todo.insert(0, t)

    def start(self, tasks: list[ClusterTask]) -> list[ClusterTask]:
        """Hand one task to each idle worker now (before ``run``: while this process works
        on something else, e.g. the first cluster); returns the tasks not handed out."""
        todo = list(tasks)
        for w in range(len(self.procs)):
            if w not in self._busy:
                self._give(w, todo, awaiting=True)
        return todo

    def decide(self, test: Any) -> None:
        """The decision to every worker whose task awaits it."""
        path = "-"
        if test is not None:
            path = str(self.dir / "decision.pkl")
            with open(path, "wb") as f:
                pickle.dump(test, f, protocol=pickle.HIGHEST_PROTOCOL)
        for w in sorted(self._awaiting):
            self._send(w, f"pp {path}")  # (a dead worker: its end is seen by run)
            self._started[w] = time.monotonic()  # (its time limit counts from now)
        self._awaiting.clear()

    def run(self, tasks: list[ClusterTask], on_done=None,
            timeout_s: float | None = None) -> dict[int, ClusterOutcome]:
        """Every task on the first free worker, after those ``start`` handed out (their
        outcomes are returned too); ``on_done(k, outcome)`` as each finishes.  Returns k ->
        outcome (a cluster whose worker died or failed has ``error`` set).  ``timeout_s``: a
        worker that has not answered its task within it (counted from the hand-over, for a
        task of ``start`` from ``decide``) is killed (a hang: a deadlock, a runaway solver)
        and its cluster given up, not run again (None or 0: no limit)."""
        import selectors

        if self._awaiting:
            raise RuntimeError("decide() must answer the started tasks before run()")
        todo = list(tasks)
        out: dict[int, ClusterOutcome] = {}
        sel = selectors.DefaultSelector()
        for w, p in enumerate(self.procs):
            if p.poll() is None or w in self._busy:
                sel.register(p.stdout, selectors.EVENT_READ, w)
        try:
            return self._run(todo, out, sel, on_done, timeout_s)
        finally:
            sel.close()

    def _run(self, todo, out, sel, on_done, timeout_s) -> dict[int, ClusterOutcome]:
        timeout_s = timeout_s or None  # (0: no limit, as None)
        busy, started = self._busy, self._started
        timed_out = False
        for w in range(len(self.procs)):
            if w not in busy and self.procs[w].poll() is None:
                self._give(w, todo)
        while busy:
            wait = None
            if timeout_s is not None:
                wait = max(0.0, min(started[w] + timeout_s for w in busy) - time.monotonic())
            events = sel.select(wait)
            for key, _ in events:
                w = key.data
                line = self.procs[w].stdout.readline()
                if not line:  # the worker died
                    sel.unregister(key.fileobj)
                    k = busy.pop(w, None)
                    if k is not None:
                        out[k] = ClusterOutcome(error=f"its worker process ended (exit "
                                                      f"{self.procs[w].wait()})", retry=True)
                        if on_done:
                            on_done(k, out[k])
                    continue
                answer = _ANSWER.match(line.strip())
                if answer is None or int(answer.group(1)) != busy.get(w):
                    logger.debug("worker %d: unexpected line %r", w, line)
                    continue
                busy.pop(w)
                k, status = int(answer.group(1)), answer.group(2)
                if status == "ok":
                    with open(self.dir / f"{k}.pkl", "rb") as f:
                        o = pickle.load(f)
                    if o.model is not None:
                        o.model = restore_model(o.model, self.dir / str(k))
                else:
                    o = ClusterOutcome(error=status)
                out[k] = o
                if on_done:
                    on_done(k, o)
                self._give(w, todo)
            # Then (after any answer that came in time was read) the workers past the limit.
            late = [] if timeout_s is None else [
                w for w in busy if time.monotonic() - started[w] > timeout_s]
            for w in late:
                k = busy.pop(w)
                timed_out = True
                self.procs[w].kill()
                self.procs[w].wait()
                sel.unregister(self.procs[w].stdout)
                out[k] = ClusterOutcome(error=f"no answer within {timeout_s:g} s (its worker "
                                              "was killed)")
                if on_done:
                    on_done(k, out[k])
        for t in todo:  # every worker died (or was killed)
            out[t.k] = ClusterOutcome(error="no worker process left", retry=not timed_out)
            if on_done:
                on_done(t.k, out[t.k])
        return out
