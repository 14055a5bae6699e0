"""Dask nodes emulated on this machine: a ``dask scheduler`` and ``dask worker`` processes on
127.0.0.1, each worker (as root, where ``unshare`` works) in a mount namespace with an empty
/tmp of its own, so that it sees none of the driver's files, as a worker on another node
would (tests/test_dask.py, ``scripts/benchmarks/survey_benchmark.py --dask_workers``)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def can_isolate() -> bool:
    """Whether workers can be given a /tmp of their own (root, and ``unshare`` allowed)."""
    return (os.geteuid() == 0 and shutil.which("unshare") is not None
            and subprocess.run(["unshare", "--mount", "true"], capture_output=True
                               ).returncode == 0)


def fresh_tmp_lines() -> str:
    """Shell lines, in a worker's own mount namespace, that put an empty tmpfs on /tmp (a
    Python environment under /tmp is bind-mounted back where it was)."""
    prefix = Path(sys.prefix).resolve()
    tmp = Path(tempfile.gettempdir()).resolve()
    if tmp not in prefix.parents:
        return f"mount -t tmpfs none {tmp} && "
    return (f"mount -t tmpfs none /mnt && mkdir /mnt/keep && mount --bind {prefix} /mnt/keep && "
            f"mount -t tmpfs none {tmp} && mkdir -p {prefix} && "
            f"mount --bind /mnt/keep {prefix} && ")


def _group_peak_MB(pgid: int) -> float:
    """The largest peak resident memory (VmHWM) of the processes in process group ``pgid``
    (a ``dask worker`` is a nanny and its worker process)."""
    peak = 0.0
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if os.getpgid(int(d.name)) != pgid:
                continue
            for line in (d / "status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    peak = max(peak, float(line.split()[1]) / 1024.0)
        except (OSError, ValueError):
            continue
    return peak


#: A single-threaded worker's environment, as docs/distributed.md advises: one BLAS/OpenMP/
#: numba thread, and no profiling of its tasks (for a dashboard nobody looks at here).
WORKER_ENVIRONMENT = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                      "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1",
                      "DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED": "False"}


class DaskWorkers:
    """A ``dask scheduler`` and ``n`` ``dask worker`` processes (one thread each) on 127.0.0.1,
    each its own process group, logging to ``root``; a context manager.  :attr:`address` is
    the scheduler's; :attr:`isolated` whether the workers had a /tmp of their own."""

    def __init__(self, root: Path, n: int = 2) -> None:
        self.root, self.isolated = Path(root), can_isolate()
        self.root.mkdir(parents=True, exist_ok=True)
        file = self.root / "scheduler.json"
        self.scheduler = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
             "--port", "0", "--no-dashboard", "--scheduler-file", str(file)],
            stdout=open(self.root / "scheduler.log", "w"), stderr=subprocess.STDOUT,
            start_new_session=True)
        self.workers: list[subprocess.Popen] = []
        self.peak_MB: list[float] = []
        try:
            deadline = time.monotonic() + 60
            while not file.exists() and time.monotonic() < deadline:
                time.sleep(0.2)
            time.sleep(0.3)
            self.address = json.loads(file.read_text())["address"]
            for k in range(n):
                cmd = [sys.executable, "-m", "distributed.cli.dask_worker", self.address,
                       "--nthreads", "1", "--no-dashboard", "--memory-limit", "0",
                       "--local-directory", "/tmp/dask-worker"]
                if self.isolated:
                    cmd = ["unshare", "--mount", "--propagation", "private", "bash", "-c",
                           fresh_tmp_lines() + "exec " + " ".join(cmd)]
                self.workers.append(subprocess.Popen(
                    cmd, stdout=open(self.root / f"worker{k}.log", "w"),
                    stderr=subprocess.STDOUT, start_new_session=True, cwd="/",
                    env={**os.environ, **WORKER_ENVIRONMENT}))
            from distributed import Client

            with Client(self.address, timeout=60, set_as_default=False) as c:
                c.wait_for_workers(n, timeout=120)
        except BaseException:
            self.close()
            raise

    def kill_worker(self, k: int) -> None:
        """SIGKILL to worker ``k``'s process group (its nanny and its worker process)."""
        os.killpg(self.workers[k].pid, signal.SIGKILL)
        self.workers[k].wait()

    def __enter__(self) -> "DaskWorkers":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """End the workers and the scheduler; :attr:`peak_MB` gets each worker's peak."""
        self.peak_MB = [_group_peak_MB(p.pid) for p in self.workers]
        for p in self.workers + [self.scheduler]:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except OSError:
                pass
            p.wait()
