"""Errors that are the user's to fix.

A :class:`UserError` is reported by the CLI as one sentence on stderr with exit code 2 and no
traceback.  Anything else is a bug and keeps its traceback (exit code 1).
"""


class UserError(Exception):
    """A problem with the user's input or options (bad path, not a database, nothing matched)."""


class ExecutorUnavailable(UserError):
    """The cluster executor the user asked for (``--scheduler_address``) cannot be used: the
    run stops, rather than lose the component."""


class DatabaseError(UserError):
    """The database file cannot be read as a COLMAP database."""


class UnverifiedModelError(Exception):
    """A reconstructed model disagrees with the verified pairs it came from.

    Raised after the verified models were written (and, with ``write_unverified``, the failed
    ones too); the CLI reports it in one sentence with exit code 3.  ``models`` holds what
    ``reconstruct`` would have returned (``{k: pycolmap.Reconstruction}``, the models that
    passed, and with ``write_unverified`` the others), ``result`` the whole MapperResult.
    """

    def __init__(self, message: str, models: dict | None = None, result: object = None):
        super().__init__(message)
        self.models = models or {}
        self.result = result


class Interrupted(KeyboardInterrupt):
    """A termination signal (SIGTERM, SIGHUP) turned into an exception.

    A subclass of KeyboardInterrupt, so it unwinds exactly like Ctrl-C: ``except Exception``
    blocks let it pass and every ``finally`` (temporary folders, half-written models) runs.
    """

    def __init__(self, signum: int) -> None:
        import signal

        self.signum = int(signum)
        try:
            self.signame = signal.Signals(self.signum).name
        except ValueError:
            self.signame = f"signal {self.signum}"
        super().__init__(self.signame)
