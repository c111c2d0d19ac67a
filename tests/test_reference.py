"""reference.timing and reference.memory, the benchmarks' timer and resident-memory reader."""

import subprocess
import sys
import time

from reference.timing import Timer, fastest, median_seconds, repeat
from tests.support.cli_runs import REPO


def test_timer_measures_wall_cpu_and_thread_time_of_its_block():
    with Timer() as timer:
        time.sleep(0.05)
        busy = time.thread_time() + 0.03
        while time.thread_time() < busy:
            pass
    done = timer.wall_s
    assert done >= 0.08 and timer.thread_s >= 0.03 and timer.cpu_s >= 0.03  # the sleep costs no CPU time
    assert timer.cpu_s < done - 0.04
    time.sleep(0.01)
    assert timer.wall_s == done  # stopped at the end of the block


def test_laps_split_the_time_since_the_start():
    clock = Timer()
    time.sleep(0.02)
    first = clock.lap()
    time.sleep(0.01)
    second = clock.lap()
    assert first >= 0.02 and second >= 0.01 and first + second <= clock.wall_s


def test_repeat_times_each_call_after_the_warmup():
    calls = []
    times = repeat(lambda: calls.append(time.sleep(0.01)), 3, warmup=2)
    assert len(calls) == 5 and len(times) == 3 and all(t >= 0.01 for t in times)
    assert median_seconds(lambda: time.sleep(0.01), 3) >= 0.01
    sleeps = iter([0.05, 0.01, 0.03])
    assert 0.01 <= fastest(lambda: time.sleep(next(sleeps)), 3).wall_s < 0.03


GROWTH = """
import mmap
from reference.memory import rss_mib
before = rss_mib()
block = mmap.mmap(-1, 64 * 2**20)
for offset in range(0, len(block), mmap.PAGESIZE):
    block[offset] = 1
during = rss_mib()
print(before, during, rss_mib(peak=True))
"""


def test_resident_memory_grows_with_touched_memory_and_the_peak_keeps_it():
    # In a fresh interpreter, on a fresh anonymous mapping whose every page is then written: a test worker that
    # already holds gigabytes may have pages reclaimed meanwhile, and its RSS need not grow (seen once in CI)
    done = subprocess.run([sys.executable, "-c", GROWTH], capture_output=True, text=True, cwd=REPO, check=True)
    before, during, peak = map(float, done.stdout.split())
    assert during - before > 48 and peak >= during
