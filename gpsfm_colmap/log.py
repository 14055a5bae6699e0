"""The package logger and a progress helper.

One logger, ``gpsfm_colmap``, for the whole package.  :func:`progress` wraps a loop in a tqdm bar
when stderr is a terminal and otherwise logs a plain line every few seconds, so that logs written
to files show stage-by-stage progress without control characters.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

logger = logging.getLogger("gpsfm_colmap")

T = TypeVar("T")

#: Seconds between two plain progress lines when stderr is not a terminal.
PLAIN_PROGRESS_INTERVAL_S = 5.0


_progress_bars = True


def disable_progress_bars() -> None:
    """Plain progress lines instead of tqdm bars, even on a terminal (a worker process: several
    workers' bars on one terminal would garble)."""
    global _progress_bars
    _progress_bars = False


def _stderr_is_terminal() -> bool:
    if not _progress_bars:
        return False
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def progress(
    iterable: Iterable[T], desc: str, total: int | None = None, unit: str = "it"
) -> Iterator[T]:
    """Iterate over ``iterable`` showing progress.

    A tqdm bar on a terminal (when the logger shows INFO), periodic ``logger.info`` lines
    otherwise; nothing when the logger is quieter than INFO.
    """
    if total is None:
        try:
            total = len(iterable)  # type: ignore[arg-type]
        except TypeError:
            total = None
    if not logger.isEnabledFor(logging.INFO):
        yield from iterable
        return
    if _stderr_is_terminal():
        from tqdm import tqdm

        yield from tqdm(iterable, desc=desc, total=total, unit=unit, leave=False)
        return
    start = last = time.perf_counter()
    n = 0
    for item in iterable:
        yield item
        n += 1
        now = time.perf_counter()
        if now - last >= PLAIN_PROGRESS_INTERVAL_S:
            last = now
            of = f"/{total}" if total is not None else ""
            logger.info("%s: %d%s %s (%.1f s)", desc, n, of, unit, now - start)


class StageTimer:
    """Wall time per named stage: ``with timer("ADMM"): ...``; ``timer.times`` is a dict."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}

    def __call__(self, name: str) -> "_Stage":
        return _Stage(self, name)


class _Stage:
    def __init__(self, timer: StageTimer, name: str) -> None:
        self.timer, self.name = timer, name

    def __enter__(self) -> "_Stage":
        logger.info("%s ...", self.name)
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        dt = time.perf_counter() - self.t0
        self.timer.times[self.name] = self.timer.times.get(self.name, 0.0) + dt
        if exc[0] is None:
            logger.info("%s done in %.2f s", self.name, dt)


class Ticker:
    """Progress for a loop whose length is only bounded (an optimiser's iterations).

    ``with Ticker("projective BA", total=100) as tick: ... tick.update(cost=c)`` — a tqdm bar on
    a terminal, a plain log line every few seconds otherwise, nothing below INFO.
    """

    def __init__(self, desc: str, total: int | None = None, unit: str = "iteration") -> None:
        self.desc, self.total, self.unit = desc, total, unit
        self.n = 0
        self._bar = None
        self._enabled = logger.isEnabledFor(logging.INFO)
        self._start = self._last = time.perf_counter()

    def __enter__(self) -> "Ticker":
        if self._enabled and _stderr_is_terminal():
            from tqdm import tqdm

            self._bar = tqdm(desc=self.desc, total=self.total, unit=self.unit, leave=False)
        return self

    def update(self, n: int = 1, **postfix: float) -> None:
        self.n += n
        if not self._enabled:
            return
        if self._bar is not None:
            self._bar.update(n)
            if postfix:
                self._bar.set_postfix({k: f"{v:.4g}" for k, v in postfix.items()}, refresh=False)
            return
        now = time.perf_counter()
        if now - self._last >= PLAIN_PROGRESS_INTERVAL_S:
            self._last = now
            extra = "".join(f", {k} {v:.4g}" for k, v in postfix.items())
            logger.info("%s: %d %s%s (%.1f s)", self.desc, self.n, self.unit + "s", extra,
                        now - self._start)

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.close()


class quiet_pycolmap:
    """Keep COLMAP's own (glog) lines off stderr unless this package logs at DEBUG.

    pycolmap's triangulator, bundle adjuster and database cache print INFO and WARNING lines of
    their own (e.g. Ceres' "Linear solver failure" on degenerate steps it then rejects); the
    package reports what matters itself, as hloc does.  Restored on exit.
    """

    def __enter__(self) -> "quiet_pycolmap":
        import pycolmap

        self._saved = pycolmap.logging.minloglevel
        if not logger.isEnabledFor(logging.DEBUG):
            pycolmap.logging.minloglevel = max(self._saved, 2)  # errors only
        return self

    def __exit__(self, *exc: object) -> None:
        import pycolmap

        pycolmap.logging.minloglevel = self._saved
