"""Stages of a run: their time and peak memory (`StageLog`), thread counts, and the fault-injection
points of the crash tests."""

from __future__ import annotations

import os
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field


# ---- resources -----------------------------------------------------------------------------------
def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:  # not Linux: the process-lifetime peak is the best we have
        import resource
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def thread_count(num_threads) -> int:
    """`num_threads` as COLMAP reads it: -1 (or anything below 1) is every core this process may use."""
    n = int(num_threads)
    if n >= 1:
        return n
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


KILL_AT_ENV = "DFSFM_KILL_AT"


def fault_point(point: str) -> None:
    """Fault injection for the crash tests: with ``DFSFM_KILL_AT=<point>`` in the environment the
    process kills itself with SIGKILL here, as a crash, an OOM kill or a power cut would stop it
    (no cleanup, no flush). Points: a stage's name at its start (`StageLog.stage`, e.g. `mapping`,
    `refine_iter1`) and `matched:<n>` once n pairs of the matching stage are on disk."""
    if os.environ.get(KILL_AT_ENV) == point:
        import signal

        os.kill(os.getpid(), signal.SIGKILL)


@dataclass
class StageLog:
    stages: dict = field(default_factory=dict)

    @contextmanager
    def stage(self, name: str):
        """Time a stage and sample its peak resident memory."""
        fault_point(name)
        peak = [_rss_bytes()]
        stop = threading.Event()

        def sample():
            while not stop.wait(0.05):
                peak[0] = max(peak[0], _rss_bytes())

        t = threading.Thread(target=sample, daemon=True)
        t.start()
        start = time.perf_counter()
        try:
            yield
        finally:
            stop.set()
            t.join()
            peak[0] = max(peak[0], _rss_bytes())
            self.stages[name] = {"seconds": round(time.perf_counter() - start, 3),
                                 "peak_memory_mb": round(peak[0] / 2 ** 20, 1)}
