"""Process pools for batch jobs, whose workers leave SIGINT and SIGTERM to the parent.

Ctrl-C reaches every process of the terminal's group and Slurm signals every process of a
job step. Workers ignore both; the parent stops, cancels what has not started, waits for
what has, and keeps only complete outputs.

The pool is the parallelism: each worker's numerical libraries (OpenBLAS, OpenMP: numpy's
matrix products, open3d) run one thread, unless the user's environment says otherwise.
Their threads wait for work by spinning: two workers with two threads each on two cores
made 3.53 photographic scenes/s, with one thread each 4.10 (2026-12-22).
"""

import os
import signal
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from multiprocessing import get_context

from kpgen.signals import leave_signals_to_parent

_STOP_SIGNALS = {signal.SIGINT, signal.SIGTERM}
WORKER_THREADS = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class WorkerPool(ProcessPoolExecutor):
    """A spawn-context pool of ``workers`` processes, each set up by ``initializer(*initargs)``.

    Workers are spawned inside `submit`, with the stop signals blocked: a new worker inherits
    the block, so it cannot die of a Ctrl-C before its start-up ignores it, and the parent
    receives any that arrived meanwhile once `submit` returns. A new worker also inherits
    `WORKER_THREADS` (one thread per numerical library) where the environment sets none.
    """

    def __init__(self, workers: int, initializer=None, initargs=()):
        super().__init__(workers, mp_context=get_context("spawn"), initializer=_start_worker,
                         initargs=(initializer, initargs))

    def submit(self, fn, /, *args, **kwargs):
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
        try:
            with _environment(WORKER_THREADS):  # what a worker spawned now starts with
                return super().submit(fn, *args, **kwargs)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)

    def __exit__(self, exc_type, exc, traceback):
        """On an error or interrupt, drop the work not yet started; always wait for the rest."""
        self.shutdown(wait=True, cancel_futures=exc_type is not None)
        return False


@contextmanager
def _environment(defaults: dict):
    """Set the ``defaults`` this process's environment lacks, for the duration."""
    added = {name: value for name, value in defaults.items() if name not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for name in added:
            del os.environ[name]


def _start_worker(initializer, initargs):
    leave_signals_to_parent()
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)
    if initializer is not None:
        initializer(*initargs)
