"""Wall time and peak memory per named stage of a job."""

import resource
import time
from collections import defaultdict
from contextlib import contextmanager


class StageTimer:
    """Accumulates seconds per stage: ``with timer("render"): ...``."""

    def __init__(self):
        self.seconds = defaultdict(float)

    @contextmanager
    def __call__(self, stage: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] += time.perf_counter() - start

    def as_dict(self) -> dict:
        return {stage: round(s, 4) for stage, s in self.seconds.items()}


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
