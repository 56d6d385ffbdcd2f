"""Stop signals: SIGINT (Ctrl-C) and SIGTERM (``kill``, Slurm, Kubernetes) stop a job cleanly.

The CLI makes both raise in the main thread (`handle_stop_signals`), so the cleanup written
for Ctrl-C runs for SIGTERM too; long loops call `raise_pending_stop`, since Python swallows
an exception raised inside a finaliser; pool workers ignore both and leave the decision to
the parent; `signals_held` defers them while a step must run whole.
"""

import functools
import signal
import sys
import threading
from contextlib import contextmanager

from kpgen.errors import Terminated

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


@contextmanager
def signals_held(deliver: bool = True):
    """Run the block with SIGINT and SIGTERM held back: one that arrives meanwhile takes effect
    when the block ends (``deliver``) or is dropped (``deliver=False``, for the cleanup of a job
    that stops anyway). Only the main thread handles signals; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []

    def hold(signum, frame):
        caught.append(signum)

    previous = {s: signal.signal(s, hold) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)
        if caught and deliver:
            signal.raise_signal(caught[0])


def stop_signals_first(function):
    """A stop signal (SIGINT, SIGTERM) that arrived during ``function`` is what it raises, also
    where the signal surfaced as another error: an extension module being imported turns it
    into an ImportError, a ctypes call (PyOpenGL's) into an ArgumentError."""

    @functools.wraps(function)
    def stopped_first(*args, **kwargs):
        try:
            return function(*args, **kwargs)
        except BaseException:
            raise_pending_stop()
            raise

    return stopped_first
