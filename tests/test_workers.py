"""Worker pools: each worker runs its numerical libraries on one thread (the pool is the
parallelism), unless the user's environment says otherwise, and the parent's environment
is left as it was."""

import os

from kpgen.workers import WORKER_THREADS, WorkerPool


def thread_settings() -> dict:
    return {name: os.environ.get(name) for name in WORKER_THREADS}


def test_workers_run_one_thread_per_library_unless_the_user_set_one(monkeypatch):
    for name in WORKER_THREADS:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")  # the user's choice
    with WorkerPool(2) as pool:
        seen = [future.result() for future in [pool.submit(thread_settings) for _ in range(4)]]
    assert seen == [{"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "3", "MKL_NUM_THREADS": "1"}] * 4
    assert thread_settings() == {"OPENBLAS_NUM_THREADS": None, "OMP_NUM_THREADS": "3", "MKL_NUM_THREADS": None}
