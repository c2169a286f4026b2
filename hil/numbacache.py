"""Where numba keeps its compiled kernels, and whether they are there yet.

Every hot loop is a numba kernel compiled with ``cache=True``: the first run
after an install compiles them (seconds to tens of seconds on a small
machine) and writes the machine code next to the sources, in
``<package>/__pycache__``; later runs load it in milliseconds.

When the package is installed where it cannot write (a root-owned or
read-only site-packages, a container image), :func:`configure` points
``NUMBA_CACHE_DIR`` at a user cache directory instead
(``$XDG_CACHE_HOME/gyrobench/numba``, default ``~/.cache/gyrobench/numba``).
It must run before numba is imported: the packages ``hil``, ``drivers``,
``fusion`` and ``replay`` call it from their ``__init__``, which Python runs
before any of their modules. A ``NUMBA_CACHE_DIR`` set by the user is left
alone.

:func:`kernels_cached` tells whether a module's kernels are already compiled
(its index files exist where numba looks for them), so a command can say it is
about to compile before it opens a device (``hil record``, ``hil warm``).

Light on purpose: the standard library only (``hil --help`` imports it).
"""

from __future__ import annotations

import hashlib
import os
import sys
import tempfile
from pathlib import Path

#: Packages whose modules hold cached kernels.
PACKAGES = ("hil", "drivers", "fusion")
#: The message a command prints before it compiles the kernels.
COMPILING = "compiling kernels (first run after install)…"


def _root() -> Path:
    """The directory holding the packages (the checkout, or site-packages)."""
    return Path(__file__).resolve().parent.parent


def writable(directory: Path) -> bool:
    """Whether numba can write its cache files in ``directory/__pycache__``
    (tried for real: permission bits say nothing on a read-only mount or to root)."""
    cache = directory / "__pycache__"
    probe = cache / f".write-test-{os.getpid()}"
    try:
        if not cache.is_dir():
            cache.mkdir()
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        os.unlink(probe)
    except OSError:
        return False
    return True


def user_cache_dir(env=os.environ) -> Path:
    """The per-user fallback: ``$XDG_CACHE_HOME/gyrobench/numba`` or ``~/.cache/...``."""
    base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "gyrobench" / "numba"


def choose(root: Path, env=os.environ, is_writable=writable) -> str | None:
    """The ``NUMBA_CACHE_DIR`` to set, or None to keep numba's own choice
    (a user setting, or a package tree it can write to)."""
    if env.get("NUMBA_CACHE_DIR"):
        return None
    if all(is_writable(root / p) for p in PACKAGES if (root / p).is_dir()):
        return None
    return str(user_cache_dir(env))


def configure(env=os.environ) -> str | None:
    """Set ``NUMBA_CACHE_DIR`` to the user cache when the package tree is not
    writable; returns what was set (None: nothing to do). Call before numba is
    imported; once it is, the setting no longer takes effect in this process."""
    if "numba" in sys.modules:
        return None
    d = choose(_root(), env)
    if d is not None:
        try:
            os.makedirs(d, exist_ok=True)
        except OSError:
            d = os.path.join(tempfile.gettempdir(), f"gyrobench-numba-{os.getuid()}")
            os.makedirs(d, exist_ok=True)
        env["NUMBA_CACHE_DIR"] = d
    return d


def cache_dir_of(module_file: str | os.PathLike, env=os.environ) -> Path:
    """Where numba keeps the cache of the kernels in ``module_file``: its
    ``__pycache__``, or under ``NUMBA_CACHE_DIR`` a folder named after the source
    directory and the SHA-1 of its path (numba's ``UserProvidedCacheLocator``)."""
    src = os.path.dirname(os.path.abspath(module_file))
    user = env.get("NUMBA_CACHE_DIR")
    if user:
        return Path(user) / f"{os.path.basename(src)}_{hashlib.sha1(src.encode()).hexdigest()}"
    return Path(src) / "__pycache__"


def kernels_cached(module_file: str | os.PathLike, env=os.environ) -> bool:
    """Whether kernels of ``module_file`` were compiled and cached for this Python
    (an ``<module>.<function>-<line>.py3X.nbi`` index file exists)."""
    d = cache_dir_of(module_file, env)
    stem = Path(module_file).stem
    tag = f".py{sys.version_info.major}{sys.version_info.minor}.nbi"
    try:
        return any(n.startswith(stem + ".") and n.endswith(tag) for n in os.listdir(d))
    except OSError:
        return False


def announce(module_files, stream=None) -> bool:
    """Print :data:`COMPILING` on stderr when any of ``module_files`` has no cached
    kernels yet; returns whether it did."""
    if all(kernels_cached(f) for f in module_files):
        return False
    stream = stream or sys.stderr
    stream.write(COMPILING + "\n")
    stream.flush()
    return True


configure()
