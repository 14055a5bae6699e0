"""A cluster worker process of controllers.cluster_pool: ``python -m
gpsfm_colmap.controllers.cluster_worker JOB`` (the protocol is in cluster_pool's docstring)."""

from __future__ import annotations

import dataclasses
import logging
import os
import pickle
import shutil
import signal
import sys
from pathlib import Path

from ..log import StageTimer, disable_progress_bars, logger, quiet_pycolmap
from .cluster_executor import ClusterJob, ClusterOutcome, ClusterTask
from .cluster_pool import strip_model
from .partitioned import reconstruct_cluster
from .plan import ClusterDecision, RunPlan


def awaited_decision() -> ClusterDecision | None:
    """The parent's decision: the next ``pp`` line on stdin (blocks).  Any
    other line (or the pipe's end) means the protocol is lost: the worker ends at once, and
    the parent runs its cluster again itself (as for a worker that died)."""
    line = sys.stdin.readline()
    key, _, path = line.strip().partition(" ")
    if key != "pp":
        logger.error("expected the cluster decision, got %r; worker ends", line)
        logging.shutdown()
        os._exit(3)
    if path == "-":
        return None
    with open(path, "rb") as f:
        return pickle.load(f)


def main(job_path: str) -> int:
    """Serve the parent's tasks until its pipe closes."""
    # The answers go to a copy of the pipe the parent reads; anything a library prints to
    # stdout goes to stderr instead.  Ctrl-C is the parent's to handle (it ends the workers).
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with open(job_path, "rb") as f:
        job: ClusterJob = pickle.load(f)
    disable_progress_bars()  # several workers' progress bars would garble
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(
        f"[%(asctime)s %(levelname)s] [worker {os.getpid()}] %(message)s", "%H:%M:%S"))
    logger.handlers[:] = [handler]
    logger.setLevel(job.log_level)
    logger.propagate = False
    out_dir = Path(job_path).parent
    # A copy of its own of the parent's private database (pycolmap opens it read-write; the
    # parent's was written and closed before the pool started).
    database_copy = None
    if job.inputs.database_copy is not None:
        database_copy = out_dir / f"database{os.getpid()}.db"
        shutil.copyfile(job.inputs.database_copy, database_copy)
    inputs = dataclasses.replace(job.inputs, database_copy=database_copy)
    with quiet_pycolmap():
        while line := sys.stdin.readline():
            k_text, _, task_path = line.strip().partition(" ")
            if k_text == "pp":  # a decision its last cluster ended without asking for
                continue
            k = int(k_text)
            try:
                with open(task_path, "rb") as f:
                    task: ClusterTask = pickle.load(f)
                timer = StageTimer()
                plan = RunPlan.resolve(job.options, job.threads).under(task.decision)
                m = reconstruct_cluster(task.k, task.image_ids, job.n_clusters, inputs,
                                        job.graph, plan, timer,
                                        awaited_decision if task.await_decision
                                        else None)
                if m is not None:
                    m = strip_model(m, out_dir / str(k))
                with open(out_dir / f"{k}.pkl", "wb") as f:
                    pickle.dump(ClusterOutcome(m, timer.times), f,
                                protocol=pickle.HIGHEST_PROTOCOL)
                status = "ok"
            except Exception as e:  # reported by the parent, which goes on without it
                status = f"error {type(e).__name__}: {e}".replace("\n", " ")
            proto.write(f"{k} {status}\n")
            proto.flush()
    return 0


if __name__ == "__main__":
    # The package's module, not this __main__ copy: what the worker pickles must name the
    # package's classes (and a relative import cannot run here).
    import importlib

    sys.exit(importlib.import_module("gpsfm_colmap.controllers.cluster_worker").main(
        sys.argv[1]))
