"""Atomic writes of files and folders: readers never see half of one, and a failed write leaves the old one in place.

Both go the same way: write into a temporary sibling (hidden, `.tmp-` prefix), fsync, then rename over the target.
A write that fails for lack of space raises NoSpaceError naming the file, the bytes needed and the bytes free.
A temporary file names its writer's pid (`.tmp-PID-XXXXXXXX<name>`): one left by a writer killed with SIGKILL is
deleted by the next write of the same target. Also here: advisory folder locks (`lock_folder`).
"""

import contextlib
import errno
import io
import os
import shutil
import tempfile

_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


def format_bytes(n: int) -> str:
    """Bytes -> "812 B", "3.4 kB", "135.2 MB", "1.1 GB" (powers of 1000)."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} B"


class FileError(OSError):
    """An OSError (errno kept) whose message starts with the file it is about; str() is that message alone."""

    def __str__(self):
        return self.strerror


class NoSpaceError(FileError):
    """A write failed for lack of space (ENOSPC, or a quota); the message names the file and the sizes."""

    def __init__(self, path, needed: int, free: int):
        message = f"{path}: no space left on device (writing {format_bytes(needed)}, {format_bytes(free)} free)"
        super().__init__(errno.ENOSPC, message)
        self.path, self.needed, self.free = str(path), needed, free


def free_bytes(path) -> int:
    """Bytes free to this process on the file system holding path (or its nearest existing folder)."""
    folder = os.path.dirname(os.path.abspath(path))
    while not os.path.isdir(folder):
        folder = os.path.dirname(folder)
    return shutil.disk_usage(folder).free


@contextlib.contextmanager
def space_reported(path, needed: int):
    """Turn an out-of-space OSError inside the block into NoSpaceError(path, needed, bytes free afterwards)."""
    try:
        yield
    except OSError as error:
        if error.errno not in _NO_SPACE:
            raise
        raise NoSpaceError(path, needed, free_bytes(path)) from None


def write_all(fd: int, data: bytes) -> None:
    """os.write until every byte of data is written (a short write is retried from where it stopped)."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


def default_file_mode() -> int:
    """0o666 less the process umask: the mode open() would give a new file."""
    return 0o666 & ~_umask()


STALE_AFTER_S = 60.0  # a temporary file untouched this long whose writer's pid is gone is a leftover


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_temporaries(path) -> list:
    """Delete the temporary files of earlier writes of `path` whose writer is gone (its pid not running here, and
    the file untouched for STALE_AFTER_S): what a SIGKILL during a write leaves. Returns the paths deleted."""
    import time

    folder, name = os.path.split(os.path.abspath(path))
    removed = []
    try:
        entries = os.listdir(folder)
    except OSError:
        return removed
    for entry in entries:
        middle = entry[len(".tmp-") : len(entry) - len(name)]
        if not (entry.startswith(".tmp-") and entry.endswith(name) and "-" in middle):
            continue
        pid = middle.split("-", 1)[0]
        stale = os.path.join(folder, entry)
        with contextlib.suppress(OSError):
            old = time.time() - os.lstat(stale).st_mtime > STALE_AFTER_S
            if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)) and old:
                os.unlink(stale)
                removed.append(stale)
    return removed


@contextlib.contextmanager
def atomic_stream(path, *, commit_on_error: bool = False):
    """Context manager yielding a binary file object on a temporary file beside `path`; on leaving, the file is
    synced and renamed to `path` (readers never see half of it). On an exception the temporary file is deleted and
    `path` untouched, unless commit_on_error (a stream whose partial content is worth keeping, e.g. a finished
    recording of the frames before a failure). The file gets the usual mode of a new file."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".tmp-{os.getpid()}-", suffix=os.path.basename(path))
    stream = os.fdopen(fd, "wb")
    committed = False

    def commit():
        stream.flush()
        os.fsync(stream.fileno())
        stream.close()
        os.replace(tmp, path)

    try:
        os.fchmod(fd, default_file_mode())
        try:
            yield stream
        except BaseException:
            if commit_on_error:
                commit()
                committed = True
            raise
        commit()
        committed = True
    finally:
        if not committed:
            stream.close()
            if os.path.exists(tmp):
                os.unlink(tmp)


def atomic_write_bytes(path, data: bytes) -> None:
    """Write bytes to path atomically (`atomic_stream`). Raises NoSpaceError on a full disk, naming the file."""
    with space_reported(path, len(data)), atomic_stream(path) as stream:
        write_all(stream.fileno(), data)


def write_synced(path, data: bytes) -> None:
    """Write bytes to a new file and fsync it (for files inside an `atomic_folder`). NoSpaceError on a full disk."""
    with space_reported(path, len(data)):
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
        try:
            write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_folder(path, *, mode: int | None = None):
    """Context manager yielding a temporary folder beside `path`; on success it replaces `path` (an existing folder
    is moved aside and deleted after the rename), on error it is deleted and `path` is untouched.

    mode: permission bits of the folder (default: those of a new folder under the umask, not mkdtemp's 0o700).
    """
    path = os.path.abspath(os.fspath(path))
    parent, name = os.path.split(path)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(dir=parent, prefix=f".tmp-{name}-")
    try:
        os.chmod(tmp, mode if mode is not None else 0o777 & ~_umask())
        yield tmp
        if os.path.isdir(path):
            old = tempfile.mkdtemp(dir=parent, prefix=f".tmp-old-{name}-")
            os.rename(path, os.path.join(old, name))
            os.rename(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def save_figure_png(fig, path) -> None:
    """Write a matplotlib figure to path as a PNG (100 dpi), atomically, and close it."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())


def atomic_write_json(path, obj) -> None:
    """Write obj as indented JSON (UTF-8), atomically."""
    import json

    atomic_write_bytes(path, json.dumps(obj, indent=1).encode())


# ----------------------------------------------------------------------------------------------- folder locks

LOCK_FILE = ".lock"


class FolderLock:
    """An advisory lock of a folder held by this process: an flock on FOLDER/.lock, which holds the holder's pid,
    host, command and start time (for the message of the process it refuses). `release()` deletes the file."""

    def __init__(self, fd: int, path: str, note: str | None):
        self.fd, self.path, self.note = fd, path, note

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.path)  # while still holding it: a process that opened this file retries on the new one
        os.close(self.fd)
        self.fd = None


def _holder(text: str) -> str:
    """The holder named in a lock file's text: "process 123 on host (command, since time)", or what it says."""
    import json

    try:
        who = json.loads(text)
        return f"process {who['pid']} on {who['host']} ({who['command']}, since {who['since']})"
    except (ValueError, KeyError, TypeError):
        return repr(text.strip()[:200]) if text.strip() else "another process"


def lock_folder(folder, what: str = "folder") -> FolderLock:
    """Lock `folder` (created when absent) for this process, or raise FileError (errno EBUSY) naming the process
    that holds it: "WHAT FOLDER is in use by process PID on HOST (COMMAND, since TIME): …". The lock goes with the
    process (flock): a holder killed by SIGKILL leaves the file but not the lock, and the next `lock_folder` takes
    it over; FolderLock.note then says so. An unwritable folder is a FileError naming it."""
    import fcntl
    import json
    import socket
    import sys
    import time

    path = os.path.join(os.fspath(folder), LOCK_FILE)
    while True:
        try:
            os.makedirs(folder, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666 & ~_umask())
        except OSError as error:
            raise FileError(error.errno, f"{folder}: cannot write the run folder ({error.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            with open(path, encoding="utf-8", errors="replace") as f:
                holder = _holder(f.read())
            os.close(fd)
            message = f"{what} {folder} is in use by {holder}: wait for it to finish, or stop it (lock {path})"
            raise FileError(errno.EBUSY, message) from None
        try:
            current = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            current = False
        if not current:  # its holder deleted it (released) between our open and our flock: lock the new one
            os.close(fd)
            continue
        left = os.read(fd, 4096).decode("utf-8", errors="replace")
        note = f"took over the lock of {_holder(left)}, which no longer holds it (killed?)" if left.strip() else None
        since = time.strftime("%Y-%m-%d %H:%M:%S")
        me = {"pid": os.getpid(), "host": socket.gethostname(), "command": " ".join(sys.argv)[:500], "since": since}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(me).encode(), 0)
        return FolderLock(fd, path, note)
