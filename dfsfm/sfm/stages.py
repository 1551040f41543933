"""Stages of a run: their time and peak memory (`StageLog`), thread counts, and the fault-injection
points of the crash tests."""

from __future__ import annotations

import ctypes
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


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                     "fsmblks", "uordblks", "fordblks", "keepcost")]


def _heap_reader():
    """glibc's `mallinfo2` as a function giving the bytes malloc has handed out and not taken back
    (all arenas, mmapped chunks included), or None where there is no glibc 2.33+."""
    try:
        fn = ctypes.CDLL(None).mallinfo2
    except (AttributeError, OSError):
        return None
    fn.restype = _MallInfo2

    def heap_bytes() -> int:
        info = fn()
        return int(info.uordblks + info.hblkhd)
    return heap_bytes


_heap_bytes = _heap_reader()


class PeakMemory:
    """Peak memory while a ``with`` block runs, sampled every `interval` seconds on a thread (and
    at both ends): `start` and `peak` in bytes, `added` = peak - start. By default the process's
    resident memory; `heap=True` the bytes malloc has handed out (glibc's `mallinfo2`; resident
    memory without glibc), which also counts a library's allocations that reuse memory the process
    freed earlier and so keeps resident (`used`: which one was measured)."""

    def __init__(self, interval: float = 0.05, heap: bool = False):
        self.interval = float(interval)
        self._read = _heap_bytes if heap and _heap_bytes is not None else _rss_bytes
        self.used = "heap" if self._read is not _rss_bytes else "resident"
        self.start = self.peak = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _sample(self):
        while not self._stop.wait(self.interval):
            self.peak = max(self.peak, self._read())

    def __enter__(self) -> "PeakMemory":
        self.start = self.peak = self._read()
        self._stop.clear()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._read())

    @property
    def added(self) -> int:
        return max(0, self.peak - self.start)


@dataclass
class StageLog:
    stages: dict = field(default_factory=dict)

    @contextmanager
    def stage(self, name: str):
        """Time a stage and sample its peak resident memory."""
        fault_point(name)
        start = time.perf_counter()
        memory = PeakMemory()
        try:
            with memory:
                yield
        finally:  # a stage that raised is recorded too
            self.stages[name] = {"seconds": round(time.perf_counter() - start, 3),
                                 "peak_memory_mb": round(memory.peak / 2 ** 20, 1)}
