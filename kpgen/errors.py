"""User-facing errors: the CLI prints them as one line and exits non-zero, never a traceback."""

import signal
import sys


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


def signal_of(interrupt: KeyboardInterrupt) -> int:
    """The signal behind a KeyboardInterrupt: SIGTERM for `Terminated`, else SIGINT."""
    return getattr(interrupt, "signum", signal.SIGINT)


_received = []


def _stop(signum, frame):
    _received.append(signum)
    raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def _quiet_about_swallowed_stops(unraisable):
    """An interrupt swallowed in a finaliser is raised again by `raise_pending_stop`, so
    Python need not print its traceback; anything else goes to the default hook."""
    if not isinstance(unraisable.exc_value, KeyboardInterrupt):
        sys.__unraisablehook__(unraisable)


def handle_stop_signals():
    """From now on SIGINT raises KeyboardInterrupt and SIGTERM `Terminated` in this
    process's main thread, and both are remembered for `raise_pending_stop`."""
    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    sys.unraisablehook = _quiet_about_swallowed_stops


def raise_pending_stop():
    """Raise again a stop signal that arrived but was swallowed: Python ignores an exception
    raised in a finaliser or weakref callback, and a signal can land in one. Long loops call
    this at each unit of work."""
    if _received:
        signum = _received[-1]
        raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def leave_signals_to_parent():
    """For pool workers: ignore SIGINT and SIGTERM, which reach the whole process group; the
    parent shuts the pool down and decides what is kept."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
