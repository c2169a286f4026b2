"""Reading TOML configs with errors that name the file and key (DESIGN.md §8)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

from hil.errors import BadInput

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


def load_toml(path: str | Path) -> dict:
    """Parse a TOML file; a missing file or a syntax error is one BadInput line."""
    from hil.paths import input_file

    path = Path(input_file(path, "config"))
    try:
        data = path.read_bytes()
    except OSError as e:
        raise BadInput(f"{path}: cannot read ({e.strerror})") from None
    if data.startswith(b"\x89MCAP"):
        raise BadInput(f"{path}: is an MCAP log, not a TOML config")
    try:
        return tomllib.loads(data.decode("utf-8-sig"))
    except UnicodeDecodeError as e:
        raise BadInput(f"{path}: not UTF-8 text (byte {e.start})") from None
    except tomllib.TOMLDecodeError as e:
        raise BadInput(f"{path}: TOML syntax error: {e}") from None


def available_memory() -> int:
    """Bytes of memory a new allocation can get (``MemAvailable`` of /proc/meminfo, else
    the physical memory)."""
    try:
        with open("/proc/meminfo", "rb") as f:
            for line in f:
                if line.startswith(b"MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        import os

        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not Linux
        return 1 << 62


def check_memory(nbytes: float, what: str) -> None:
    """Refuse up front a job whose estimated memory (``nbytes``) exceeds what is available."""
    avail = available_memory()
    if nbytes > avail:
        try:
            nbytes = float(nbytes)
        except OverflowError:           # an integer past float range: more than any machine
            nbytes = math.inf
        raise BadInput(f"{what}: needs about {_gib(nbytes)} of memory, {_gib(avail)} is available")


def _gib(n: float) -> str:
    if not math.isfinite(n):
        return "more than 1e300 bytes"
    return f"{n / 2**30:.3g} GiB" if n >= 2**30 else f"{n / 2**20:.3g} MiB"


class Section:
    """A config table with typed getters; every error names ``where.key``."""

    def __init__(self, data: dict, where: str, allowed: set[str] | None = None) -> None:
        if not isinstance(data, dict):
            raise BadInput(f"{where}: expected a table")
        self.data = data
        self.where = where
        if allowed is not None:
            unknown = sorted(set(data) - allowed)
            if unknown:
                raise BadInput(f"{where}.{unknown[0]}: unknown key (known: {', '.join(sorted(allowed))})")

    def _get(self, key, default):
        if key not in self.data:
            if default is _REQUIRED:
                raise BadInput(f"{self.where}.{key}: missing")
            return default, False
        return self.data[key], True

    def number(self, key: str, default=None, *, positive=False, minimum=None, integer=False):
        value, given = self._get(key, _REQUIRED if default is None else default)
        if not given:
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise BadInput(f"{self.where}.{key}: expected a number, got {value!r}")
        if integer and not float(value).is_integer():
            raise BadInput(f"{self.where}.{key}: expected an integer, got {value!r}")
        if positive and value <= 0:
            raise BadInput(f"{self.where}.{key}: must be > 0, got {value!r}")
        if minimum is not None and value < minimum:
            raise BadInput(f"{self.where}.{key}: must be >= {minimum}, got {value!r}")
        return int(value) if integer else float(value)

    def string(self, key: str, default=None, choices=None) -> str:
        value, given = self._get(key, _REQUIRED if default is None else default)
        if given and not isinstance(value, str):
            raise BadInput(f"{self.where}.{key}: expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise BadInput(f"{self.where}.{key}: expected one of {', '.join(map(repr, choices))}, got {value!r}")
        return value

    def table(self, key: str, allowed: set[str] | None = None) -> "Section":
        value = self.data.get(key, {})
        return Section(value, f"{self.where}.{key}", allowed)


_REQUIRED = object()
