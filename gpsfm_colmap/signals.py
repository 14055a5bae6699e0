"""Signal handling of a run, in one place.

* :func:`termination_signals_raise` — SIGTERM and SIGHUP raise
  :class:`~gpsfm_colmap.errors.Interrupted` (a KeyboardInterrupt) meanwhile, so that they unwind
  a run exactly like Ctrl-C: every ``finally`` runs, no temporary folder is left (the CLI);
* :func:`signals_deferred` — SIGINT, SIGTERM and SIGHUP are held back meanwhile and the first one
  is acted on afterwards: writing the models (a model is never half-renamed), and the CLI's start
  while numpy, scipy and pycolmap import (a Ctrl-C inside an extension module's import would
  otherwise end in a traceback).

Both leave a signal that is ignored (``nohup``, a background job's SIGINT) ignored, restore the
previous handlers on the way out, and do nothing off the main thread (Python runs signal handlers
there only).  Only the standard library is imported, so the CLI can install them before its heavy
imports.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import AbstractContextManager, contextmanager

from .errors import Interrupted

#: Signals that end a run like Ctrl-C does (exit code 128 + signal number).
TERMINATION_SIGNALS: tuple[int, ...] = tuple(
    getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name)
)
#: Ctrl-C and the termination signals.
INTERRUPT_SIGNALS: tuple[int, ...] = (signal.SIGINT,) + TERMINATION_SIGNALS


@contextmanager
def signals_handled(signals: Iterable[int], handler: Callable[[int, object], None]
                    ) -> Iterator[None]:
    """``handler`` for each of ``signals`` meanwhile (the previous handlers restored after)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {}
    try:
        for s in signals:
            h = signal.getsignal(s)
            if h is signal.SIG_IGN or h is None:  # ignored (nohup), or not Python's to restore
                continue
            old[s] = signal.signal(s, handler)
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _raise_interrupted(signum: int, frame: object) -> None:
    raise Interrupted(signum)


def termination_signals_raise() -> AbstractContextManager[None]:
    """SIGTERM/SIGHUP raise :class:`~gpsfm_colmap.errors.Interrupted` meanwhile."""
    return signals_handled(TERMINATION_SIGNALS, _raise_interrupted)


@contextmanager
def signals_deferred(what: str | None = "writing the models") -> Iterator[None]:
    """Hold SIGINT/SIGTERM/SIGHUP back meanwhile; act on the first one afterwards.

    ``what`` names the work for the warning logged when a signal arrives (None: no warning).
    """
    pending: list[int] = []

    def hold(signum: int, frame: object) -> None:
        if not pending and what:
            from .log import logger

            logger.warning("%s received: finishing %s first", signal.Signals(signum).name, what)
        pending.append(signum)

    try:
        with signals_handled(INTERRUPT_SIGNALS, hold):
            yield
    finally:
        if pending:  # the previous handlers are back: raises KeyboardInterrupt/Interrupted
            signal.raise_signal(pending[0])
