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
    `refine_iter1`), `matched:<n>` once n pairs of the matching stage are on disk, and `coarse_child`
    at the start of a coarse stage run in a child process (`mapping.retry_scales`)."""
    if os.environ.get(KILL_AT_ENV) == point:
        import signal

        os.kill(os.getpid(), signal.SIGKILL)


def _malloc_trim():
    """glibc's `malloc_trim`, looked up once (None without glibc)."""
    try:
        return getattr(ctypes.CDLL(None), "malloc_trim", None)
    except OSError:
        return None


_MALLOC_TRIM = _malloc_trim()


def _reset_resident_peak() -> bool:
    """Return freed heap memory to the system (glibc's `malloc_trim`) and reset the kernel's record
    of this process's peak resident size (`VmHWM`, through /proc/self/clear_refs); False where
    either is unavailable. After it the peak counts what is allocated anew, also by code that holds
    the GIL (a sampling thread sees nothing then)."""
    if _MALLOC_TRIM is None:
        return False
    _MALLOC_TRIM(0)
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return _resident_peak() is not None
    except OSError:
        return False


def _resident_peak() -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


class PeakMemory:
    """Peak resident memory while a ``with`` block runs, sampled every `interval` seconds on a
    thread (and at both ends): `start` and `peak` in bytes, `added` = peak - start.
    `kernel_peak=True` first returns freed heap memory to the system and resets the kernel's peak
    (Linux with glibc; `used` says whether it did): the peak then also covers allocations made while
    a library holds the GIL, as pycolmap's bundle adjustment does, and memory the block reuses from
    earlier frees counts as well instead of staying resident unseen."""

    def __init__(self, interval: float = 0.05, kernel_peak: bool = False):
        self.interval = float(interval)
        self.kernel_peak = bool(kernel_peak)
        self.used = "sampled"
        self.start = self.peak = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _sample(self):
        while not self._stop.wait(self.interval):
            self.peak = max(self.peak, _rss_bytes())

    def __enter__(self) -> "PeakMemory":
        if self.kernel_peak and _reset_resident_peak():
            self.used = "kernel"
        self.start = self.peak = _rss_bytes()
        self._stop.clear()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes())
        if self.used == "kernel":
            self.peak = max(self.peak, _resident_peak() or 0)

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
