"""The one timer of the benchmarks: wall-clock, process-CPU and thread-CPU seconds of a block of code.

    with Timer() as timer:
        work()
    timer.wall_s, timer.cpu_s, timer.thread_s

`lap()` splits a block into stages (wall seconds since the previous lap); `repeat`, `median_seconds` and `fastest`
time a callable several times.
"""

import statistics
import time


def _clocks() -> tuple:
    return time.perf_counter(), time.process_time(), time.thread_time()


class Timer:
    """Seconds since it was made (or entered), up to now or to the end of its `with` block: `wall_s` (wall clock),
    `cpu_s` (CPU time of this process, all its threads), `thread_s` (CPU time of the calling thread)."""

    def __init__(self):
        self._restart()

    def _restart(self):
        self._start = self._lap = _clocks()
        self._stop = None

    def __enter__(self):
        self._restart()
        return self

    def __exit__(self, *exc_info):
        self._stop = _clocks()

    def _elapsed(self, index: int) -> float:
        return (self._stop or _clocks())[index] - self._start[index]

    @property
    def wall_s(self) -> float:
        return self._elapsed(0)

    @property
    def cpu_s(self) -> float:
        return self._elapsed(1)

    @property
    def thread_s(self) -> float:
        return self._elapsed(2)

    def lap(self) -> float:
        """Wall seconds since the previous lap (or the start)."""
        now = _clocks()
        seconds, self._lap = now[0] - self._lap[0], now
        return seconds


def repeat(run, reps: int, *, warmup: int = 0) -> list:
    """Wall seconds of each of `reps` calls of run() (after `warmup` untimed calls)."""
    for _ in range(warmup):
        run()
    times = []
    for _ in range(reps):
        with Timer() as timer:
            run()
        times.append(timer.wall_s)
    return times


def median_seconds(run, reps: int, *, warmup: int = 0) -> float:
    """The median of `repeat(run, reps, warmup=warmup)`."""
    return statistics.median(repeat(run, reps, warmup=warmup))


def fastest(run, reps: int) -> Timer:
    """The Timer of the fastest (in wall seconds) of `reps` calls of run() (the machine may be shared)."""
    timers = []
    for _ in range(reps):
        with Timer() as timer:
            run()
        timers.append(timer)
    return min(timers, key=lambda timer: timer.wall_s)
