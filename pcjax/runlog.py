"""Run logging and progress: the console, OUT/train.log, OUT/metrics.jsonl and one progress bar for long work.

Library code reports through these objects (or through a `progress(done, total)` callable); only the command lines
decide to print.
"""

import json
import math
import os
import sys
import time

from pcjax.files import atomic_write_bytes


def format_duration(seconds: float) -> str:
    """Seconds -> "1h02m", "3m07s", "42s" or "--" when not finite."""
    if not math.isfinite(seconds):
        return "--"
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    if hours:
        return f"{hours}h{minutes:02d}m"
    return f"{minutes}m{secs:02d}s" if minutes else f"{secs}s"


class Progress:
    """One status line: label, done/total, a bar, rate (unit/s), ETA and an optional note.

    Rewritten in place on a terminal, else printed every `every_s` seconds (and at the end). With
    `skip_first` the clock starts at the first update, so a first item that includes compilation is left out
    of the rate. Call it as `progress(done, total)` (a callback for library code) or `update(done, note=...)`.
    """

    def __init__(self, total: int, *, label: str, unit: str = "images", every_s: float = 10.0, skip_first=False,
                 stream=None, enabled: bool = True):  # fmt: skip
        self.total, self.label, self.unit, self.every_s = total, label, unit, every_s
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = self.stream.isatty()
        self.t0 = None if skip_first else time.perf_counter()
        self.done0 = 0
        self.last_print = -math.inf
        self.rate = math.nan

    def __call__(self, done: int, total: int | None = None) -> float:
        if total is not None:
            self.total = total
        return self.update(done)

    def update(self, done: int, note: str = "") -> float:
        """Report `done` items finished. Returns the rate in items/s (nan until measurable)."""
        now = time.perf_counter()
        if self.t0 is None:
            self.t0, self.done0 = now, done
        elapsed = now - self.t0
        timed = done - self.done0
        self.rate = timed / elapsed if timed > 0 and elapsed > 0 else math.nan
        if not self.enabled:
            return self.rate
        finished = done >= self.total
        interval = 0.2 if self.tty else self.every_s
        if now - self.last_print < interval and not finished:
            return self.rate
        self.last_print = now
        eta = (self.total - done) / self.rate if self.rate > 0 else math.nan
        fraction = min(done / self.total, 1.0) if self.total else 1.0
        bar = "#" * int(20 * fraction)
        line = (
            f"{self.label}: {done}/{self.total} {self.unit} [{bar:<20}] {self.rate:7.1f} {self.unit}/s "
            f"ETA {format_duration(eta)}"
        )
        line += f" | {note}" if note else ""
        if self.tty:
            self.stream.write("\r" + line.ljust(110) + ("\n" if finished else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()
        return self.rate


def read_jsonl(path) -> list:
    """Records of a JSON-lines file; [] when it does not exist."""
    if not os.path.isfile(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


class RunLog:
    """Console + OUT/train.log + OUT/metrics.jsonl; silent (except errors) on processes other than 0."""

    def __init__(self, out: str, enabled: bool):
        self.enabled = enabled
        self.metrics_path = os.path.join(out, "metrics.jsonl")
        self._log = self._metrics = None
        if enabled:
            os.makedirs(out, exist_ok=True)
            self._log = open(os.path.join(out, "train.log"), "a")
            self._metrics = open(self.metrics_path, "a")

    def _write_log(self, text: str) -> None:
        self._log.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {text}\n")
        self._log.flush()

    def info(self, text: str) -> None:
        if not self.enabled:
            return
        print(text, flush=True)
        self._write_log(text)

    def error(self, text: str) -> None:
        print(f"error: {text}", file=sys.stderr, flush=True)
        if self.enabled:
            self._write_log(f"error: {text}")

    def record(self, entry: dict) -> None:
        if self.enabled:
            self._metrics.write(json.dumps(entry) + "\n")
            self._metrics.flush()

    def truncate_after(self, step: int) -> None:
        """Drop records past `step` (left by an interrupted run that is being resumed from `step`)."""
        if not self.enabled:
            return
        self._metrics.close()
        kept = [r for r in read_jsonl(self.metrics_path) if r.get("step", 0) <= step]
        atomic_write_bytes(self.metrics_path, "".join(json.dumps(r) + "\n" for r in kept).encode())
        self._metrics = open(self.metrics_path, "a")

    def close(self) -> None:
        for handle in (self._log, self._metrics):
            if handle is not None:
                handle.close()
