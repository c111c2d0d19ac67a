"""Run logging and progress: the console, OUT/train.log, OUT/metrics.jsonl and one progress bar for long work.

Library code reports through these objects (or through a `progress(done, total)` callable); only the command lines
decide to print.
"""

import contextlib
import errno
import json
import math
import os
import sys
import time
import warnings

from pcjax.files import FileError, NoSpaceError, atomic_write_bytes, free_bytes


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


def read_jsonl(path, warn=None) -> list:
    """Records (dicts) of a JSON-lines file; [] when it does not exist.

    A last line that does not parse (a write cut short) is skipped and reported through warn(message) (default
    warnings.warn); any other bad line raises ValueError naming the file and the line.
    """
    if not os.path.isfile(path):
        return []
    with open(path, encoding="utf-8", errors="replace") as f:
        lines = f.read().split("\n")
    records = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as error:
            if number == len(lines):
                (warn or warnings.warn)(f"{path}: line {number} is incomplete (a write cut short); skipped")
                break
            raise ValueError(f"{path}: line {number}: not JSON ({error.msg})") from None
        if not isinstance(record, dict):
            raise ValueError(f"{path}: line {number}: not a JSON object")
        records.append(record)
    return records


class AppendOnlyFile:
    """A file that gets whole lines appended, each in one os.write (readers never see half a line).

    A failed or short write is undone (the file cut back to its length before) and reported once through
    warn(message), naming the file; the file then gets no more lines (the run goes on).
    """

    def __init__(self, path: str, warn):
        self.path, self.warn = path, warn
        self.fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)

    def append(self, text: str) -> None:
        if self.fd is None:
            return
        data = text.encode()
        size = os.fstat(self.fd).st_size
        try:
            if os.write(self.fd, data) != len(data):
                raise OSError(errno.ENOSPC, "short write")
        except OSError as error:
            with contextlib.suppress(OSError):
                os.ftruncate(self.fd, size)
            if error.errno == errno.ENOSPC:
                problem = str(NoSpaceError(self.path, len(data), free_bytes(self.path)))
            else:
                problem = f"{self.path}: cannot write ({error.strerror or error})"
            self.warn(f"{problem}; no more lines go to it")
            self.close()

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


class RunLog:
    """Console + OUT/train.log + OUT/metrics.jsonl; silent (except errors) on processes other than 0.

    Writing to the files never raises: a failure is reported once on the console (see AppendOnlyFile).
    An OUT that cannot be created or written raises OSError naming it.
    """

    def __init__(self, out: str, enabled: bool):
        self.enabled = enabled
        self.metrics_path = os.path.join(out, "metrics.jsonl")
        self._log = self._metrics = None
        if enabled:
            try:
                os.makedirs(out, exist_ok=True)
                self._log = AppendOnlyFile(os.path.join(out, "train.log"), self.warning)
                self._metrics = AppendOnlyFile(self.metrics_path, self.warning)
            except OSError as error:
                self.close()
                raise FileError(error.errno, f"{out}: cannot write the run folder ({error.strerror})") from None

    def _write_log(self, text: str) -> None:
        self._log.append(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {text}\n")

    def info(self, text: str) -> None:
        if not self.enabled:
            return
        print(text, flush=True)
        self._write_log(text)

    def warning(self, text: str) -> None:
        """On the console only (also on processes other than 0): the log files may be what failed."""
        print(f"warning: {text}", file=sys.stderr, flush=True)

    def error(self, text: str) -> None:
        print(f"error: {text}", file=sys.stderr, flush=True)
        if self.enabled:
            self._write_log(f"error: {text}")

    def record(self, entry: dict) -> None:
        if self.enabled:
            self._metrics.append(json.dumps(entry) + "\n")

    def truncate_after(self, step: int) -> None:
        """Drop records past `step` (left by an interrupted run that is being resumed from `step`)."""
        if not self.enabled:
            return
        self._metrics.close()
        kept = [r for r in read_jsonl(self.metrics_path, warn=self.warning) if r.get("step", 0) <= step]
        atomic_write_bytes(self.metrics_path, "".join(json.dumps(r) + "\n" for r in kept).encode())
        self._metrics = AppendOnlyFile(self.metrics_path, self.warning)

    def close(self) -> None:
        for handle in (self._log, self._metrics):
            if handle is not None:
                handle.close()
