"""Small checks on the files a command reads and writes (DESIGN.md §8)."""

from __future__ import annotations

import errno
import math
import os
import stat
from contextlib import contextmanager
from pathlib import Path

from hil.errors import BadInput, DeviceError

#: errno values that mean "the disk (or quota) cannot take more": exit 3, not 2.
DISK_ERRNOS = frozenset(e for e in (getattr(errno, n, None) for n in ("ENOSPC", "EDQUOT", "EFBIG", "EIO"))
                        if e is not None)


def input_file(path, what: str = "input file") -> str:
    """``path`` as str if it is an existing regular file; else one-line :class:`BadInput`.

    A FIFO, socket or device would block a reader forever or feed it
    endless bytes, so only regular files (or symlinks to them) are read.
    """
    path = str(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise BadInput(f"{path}: no such file") from None
    except OSError as e:
        raise BadInput(f"{path}: cannot open: {e.strerror}") from None
    if stat.S_ISDIR(st.st_mode):
        raise BadInput(f"{path}: is a folder, the {what} must be a file")
    if not stat.S_ISREG(st.st_mode):
        kind = "a FIFO" if stat.S_ISFIFO(st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode) \
            else "a device"
        raise BadInput(f"{path}: is {kind}, not a regular file; the {what} must be a file")
    return path


def same_file(a, b) -> bool:
    """Do ``a`` and ``b`` name one file (same device and inode: hard links and symlinks too)?"""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def distinct_output(src, out) -> None:
    """Refuse to write a command's output over one of its inputs: nothing recorded is lost.

    ``src`` is one path or several. Files are compared by identity
    (:func:`os.path.samefile`), so a hard link or a symlink to an input is
    refused as well as the same name.
    """
    srcs = [src] if isinstance(src, (str, os.PathLike)) else list(src)
    for s in srcs:
        if s is not None and same_file(s, out):
            raise BadInput(f"{out}: is the input file {s}; write the output to another path")


def check_output(out, inputs=()) -> str:
    """A file path a command may write: not one of ``inputs``, not a folder.

    Writing an existing file's name replaces it (as ``-o`` says); writing
    over an input, or over a folder, is refused with one line.
    """
    out = str(out)
    distinct_output([i for i in inputs if i is not None], out)
    if os.path.isdir(out):
        raise BadInput(f"{out}: is a folder, the output must be a file path")
    return out


def holds_data(path) -> bool:
    """Does ``path`` hold something a write would destroy: a non-empty file or a non-empty
    folder (directly or through a symlink)? An absent path, an empty file (as ``mktemp``
    leaves), an empty folder and a device or FIFO (``-o /dev/stdout``) hold nothing."""
    try:
        st = os.stat(path)
    except OSError:
        return False
    if stat.S_ISREG(st.st_mode):
        return st.st_size > 0
    if stat.S_ISDIR(st.st_mode):
        try:
            with os.scandir(path) as it:
                return next(it, None) is not None
        except OSError:
            return True          # a folder we cannot list may hold anything
    return False


def refuse_existing(paths, force: bool) -> None:
    """Refuse to overwrite an output that holds data unless ``force`` (``--force``).

    ``paths`` is one path or several (None entries are skipped): a command's
    output file or folder, and any extra output it writes (``--junit``,
    ``--plot``). Like ``ros2 bag record -o``, nothing is replaced by accident.
    """
    if force:
        return
    for p in ([paths] if isinstance(paths, (str, os.PathLike)) else list(paths)):
        if p is not None and holds_data(p):
            kind = "folder" if os.path.isdir(p) else "file"
            raise BadInput(f"{p}: the output {kind} exists; give --force to overwrite it")


def free_link_path(link) -> str:
    """A path where a symlink may be placed: absent, or a symlink this tool left (to a pty).

    A regular file, folder or any other link target is never replaced.
    """
    link = str(link)
    if os.path.islink(link):
        if os.readlink(link).startswith("/dev/pts/"):
            return link
        raise BadInput(f"{link}: is a symlink to {os.readlink(link)}, not to a pty; "
                       "give a path that does not exist")
    if os.path.lexists(link):
        raise BadInput(f"{link}: exists and is not a pty symlink; give a path that does not exist")
    return link


def close_quietly(fd: int | None) -> None:
    """Close a file descriptor that may already be gone (a device that vanished, a pty hung up)."""
    if fd is None:
        return
    try:
        os.close(fd)
    except OSError:
        pass


def disk_error(path, e: OSError) -> DeviceError:
    """A write that failed at the OS (disk full, quota, I/O error) as a one-line exit-3 error."""
    return DeviceError(f"{path}: cannot write: {e.strerror or e} (errno {e.errno})")


@contextmanager
def writing(path):
    """Turn an OSError raised while writing ``path`` into one line naming it (exit 3 for a
    full disk or an I/O error, exit 2 when the path cannot be opened at all)."""
    try:
        yield
    except OSError as e:
        if e.errno in DISK_ERRNOS:
            raise disk_error(path, e) from None
        raise BadInput(f"{path}: cannot write: {e.strerror or e}") from None


def write_text(path, text: str) -> None:
    """Write a text output file (UTF-8); a full disk names the file (exit 3), and the
    files written before it stay as they are."""
    with writing(path):
        Path(path).write_text(text, encoding="utf-8")


def strict_json(obj):
    """NaN/inf to None and numpy values to Python ones, for strict JSON."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return strict_json(obj.tolist())
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def csv_rows(t_ns, values) -> str:
    """CSV text of rows ``t_ns,v0,v1,…`` with ``%.17g`` (every float64 exact on
    re-reading), formatted by one %-operation for the whole block."""
    import numpy as np

    t_ns = np.asarray(t_ns, np.int64)
    values = np.asarray(values, np.float64)
    n, c = values.shape
    if n == 0:
        return ""
    row = "%d" + ",%.17g" * c + "\n"
    flat = np.empty((n, c + 1), dtype=object)
    flat[:, 0] = t_ns.tolist()
    flat[:, 1:] = values.tolist()
    return (row * n) % tuple(flat.ravel().tolist())
