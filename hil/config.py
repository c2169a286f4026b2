"""Reading TOML configs with errors that name the file and key (DESIGN.md §8)."""

from __future__ import annotations

import math
import os
import re
import sys
from pathlib import Path

from hil.errors import BadInput
from hil.paths import input_file
from hil.units import parse_duration

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


def load_toml(path: str | Path) -> dict:
    """Parse a TOML file; a missing file or a syntax error is one BadInput line."""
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


# --------------------------------------------------------------------------- values
# One checker per kind of value; each error names ``where`` and what was expected.

#: a device or bus name: a letter, then letters, digits, '_' and '-'
NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_-]*$")
#: an array name (a log topic): a letter, then letters, digits and '_'
ARRAY_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


def int_value(value, where: str, *, lo: int | None = None, hi: int | None = None,
              what: str = "an integer", hex_ok: bool = False) -> int:
    """An integer (``hex_ok``: also a string like "0x68") within ``lo..hi``."""
    if hex_ok and isinstance(value, str):
        try:
            value = int(value, 0)
        except ValueError:
            raise BadInput(f"{where}: expected {what} (e.g. 0x68), got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise BadInput(f"{where}: expected {what}, got {value!r}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        rng = f"{lo:#04x}..{hi:#04x}" if hex_ok else f"{lo}..{hi}"
        shown = f"{value:#04x}" if hex_ok and value >= 0 else repr(value)
        raise BadInput(f"{where}: {shown} is out of range (expected {what} in {rng})")
    return value


def name_value(value, where: str, pattern=NAME, what: str = "a name") -> str:
    """A name matching ``pattern`` (:data:`NAME` or :data:`ARRAY_NAME`)."""
    if not isinstance(value, str):
        raise BadInput(f"{where}: expected {what} (a string), got {value!r}")
    if not pattern.match(value):
        allowed = "letters, digits, '_'" + ("" if pattern is ARRAY_NAME else " and '-'")
        raise BadInput(f"{where}: {value!r} is not a valid name (a letter, then {allowed})")
    return value


def number_value(value, where: str, *, positive: bool = False, minimum=None) -> float:
    """A finite number (``positive``: > 0; ``minimum``: >= it)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise BadInput(f"{where}: expected a number, got {value!r}")
    if positive and value <= 0:
        raise BadInput(f"{where}: must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise BadInput(f"{where}: must be >= {minimum}, got {value!r}")
    return float(value)


def seconds_value(value, where: str) -> float:
    """A time in seconds >= 0: a number, or a string like "250ms", "2s", "1m"."""
    if isinstance(value, str):
        return parse_duration(value, where)
    return number_value(value, where, minimum=0.0)


def array_of_tables(top: dict, key: str, where: str) -> list:
    """``top[key]`` as a list of tables (``[[key]]``), empty when absent."""
    value = top.get(key, [])
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise BadInput(f"{where}: expected an array of tables ([[{key}]])")
    return value
