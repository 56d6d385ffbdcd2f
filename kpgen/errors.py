"""User-facing errors: the CLI prints them as one line and exits non-zero, never a traceback."""

import signal


class KpgenError(Exception):
    """A problem the user can fix; the message says what it is."""


class InputError(KpgenError):
    """Bad user input; the message names the file (when there is one) and the problem."""

    def __init__(self, problem: str, path=None):
        self.path = None if path is None else str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)


class SetupError(KpgenError):
    """The machine lacks something kpgen needs (a GL platform, a system library)."""


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived (what ``kill``, Slurm and Kubernetes send before they stop a job).

    A KeyboardInterrupt, so that every cleanup written for Ctrl-C runs for it too.
    """

    signum = signal.SIGTERM


class Interrupted(KpgenError):
    """A job stopped by SIGINT or SIGTERM after cleaning up; the message says what was kept.
    The CLI exits with 128 + the signal's number, as a shell does."""

    def __init__(self, message: str, signum: int = signal.SIGINT):
        self.signum = signum
        super().__init__(message)
