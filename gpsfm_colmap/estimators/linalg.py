"""Small numerical helpers shared by the estimators."""

from __future__ import annotations

import numpy as np

__all__ = ["normalize_rows", "SingleThreadedBLAS"]


def normalize_rows(a: np.ndarray) -> np.ndarray:
    """Rows (last axis) of ``a`` (..., d) scaled to unit norm; zero rows stay zero."""
    n = np.sqrt(np.einsum("...i,...i->...", a, a))[..., None]
    return a / np.where(n > 0, n, 1.0)


def _openblas_thread_controls() -> list[tuple]:
    """(get, set) pairs of every OpenBLAS loaded in this process (numpy's and scipy's).

    Linux only (reads /proc/self/maps); empty elsewhere or when the symbols are missing.
    """
    import ctypes

    out = []
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower() and "/" in ln})
    except OSError:
        return out
    for path in paths:
        try:
            lib = ctypes.CDLL(path)  # already loaded: the same handle
        except OSError:
            continue
        for pre, suf in (("scipy_openblas_", "64_"), ("scipy_openblas_", ""), ("openblas_", "64_"),
                         ("openblas_", "")):
            get = getattr(lib, f"{pre}get_num_threads{suf}", None)
            put = getattr(lib, f"{pre}set_num_threads{suf}", None)
            if get is not None and put is not None:
                put.argtypes = [ctypes.c_int]
                out.append((get, put))
                break
    return out


class BLASThreads:
    """Run a block with every loaded OpenBLAS on ``n`` threads, restoring the counts after
    (nothing when ``enabled`` is False): e.g. the few large dense factorizations (the
    projective BA's reduced camera system above ~1000 unknowns) inside a
    :class:`SingleThreadedBLAS` block."""

    def __init__(self, n: int, enabled: bool = True) -> None:
        self.n = max(1, int(n))
        self.enabled = enabled
        self.saved: list[tuple] = []

    def __enter__(self) -> "BLASThreads":
        if self.enabled:
            try:
                for get, put in _openblas_thread_controls():
                    self.saved.append((put, int(get())))
                    put(self.n)
            except Exception:  # never let thread control break the solver
                pass
        return self

    def __exit__(self, *exc: object) -> None:
        for put, count in self.saved:
            try:
                put(count)
            except Exception:
                pass
        self.saved = []


class SingleThreadedBLAS(BLASThreads):
    """Run a block with every loaded OpenBLAS on one thread, restoring the counts after.

    The BA's and EFNS's BLAS / LAPACK calls are small (≤ a few thousand unknowns, or stacks of
    9×9): threads gain nothing there, and on a busy machine OpenBLAS's spinning threads made
    the reduced-system solve 10-40x slower (measured: 396×396 solve 78 ms with 2 threads under
    load, 2 ms with one).  Where these stages use several cores they do it themselves (numba
    kernels, a thread per EFNS chunk), so BLAS must not add threads of its own.
    """

    def __init__(self, enabled: bool = True) -> None:
        super().__init__(1, enabled)
