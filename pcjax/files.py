"""Atomic writes of files and folders: readers never see half of one, and a failed write leaves the old one in place.

Both go the same way: write into a temporary sibling (hidden, `.tmp-` prefix), fsync, then rename over the target.
"""

import contextlib
import io
import os
import shutil
import tempfile


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


def _default_file_mode() -> int:
    """0o666 less the process umask: the mode open() would give a new file."""
    return 0o666 & ~_umask()


def atomic_write_bytes(path, data: bytes) -> None:
    """Write bytes to path via a temporary file in the same folder and a rename: readers never see half a file.

    The file gets the usual mode of a new file (not mkstemp's private 0o600).
    """
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        os.fchmod(fd, _default_file_mode())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_synced(path, data: bytes) -> None:
    """Write bytes to a new file and fsync it (for files inside an `atomic_folder`)."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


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
