"""Atomic file writes: readers never see half a file, and a failed write leaves the old file in place."""

import io
import os
import tempfile


def _default_file_mode() -> int:
    """0o666 less the process umask: the mode open() would give a new file."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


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
