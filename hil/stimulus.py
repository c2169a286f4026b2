"""Rate stimulus profiles Ω(t), one per axis (rad/s).

Each profile is a small frozen dataclass with a vectorised ``__call__(t)``
(t in seconds, float64 array) evaluated at every internal half step of the
truth model. Profiles are built from config tables with :func:`from_config`:

    {type = "constant", value = 0.1}
    {type = "sine", amplitude = 0.1, frequency = 10.0, phase = 0.0, offset = 0.0}
    {type = "steps", times = [0.0, 1.0, 2.0], values = [0.0, 0.5, -0.5]}
    {type = "chirp", amplitude = 0.1, f0 = 1.0, f1 = 100.0, duration = 10.0, method = "linear"}
    {type = "table", file = "rate-table.csv", column = "z", units = "deg/s"}

Values are rad/s unless ``units = "deg/s"`` is given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.errors import BadInput
from hil.paths import input_file

AXES = ("x", "y", "z")
_UNITS = {"rad/s": 1.0, "deg/s": math.pi / 180.0}
#: Largest rate a stimulus may ask for, rad/s (≈ 573 000 °/s: two orders of magnitude
#: above the widest MEMS gyro range, ±4000 °/s; beyond it the truth model overflows).
MAX_RATE = 1.0e4
#: Highest stimulus frequency, Hz (the truth model's internal step is far coarser).
MAX_FREQUENCY = 1.0e6


@dataclass(frozen=True)
class Constant:
    value: float = 0.0

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return np.full(np.shape(t), self.value, dtype=np.float64)


@dataclass(frozen=True)
class Sine:
    amplitude: float
    frequency: float
    phase: float = 0.0  # rad
    offset: float = 0.0

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return self.offset + self.amplitude * np.sin(2.0 * math.pi * self.frequency * t + self.phase)


@dataclass(frozen=True)
class Steps:
    """Piecewise constant: ``values[i]`` from ``times[i]`` on (0 before the first time)."""

    times: tuple[float, ...]
    values: tuple[float, ...]

    def __call__(self, t: np.ndarray) -> np.ndarray:
        idx = np.searchsorted(np.asarray(self.times), t, side="right") - 1
        vals = np.concatenate([[0.0], np.asarray(self.values, np.float64)])
        return vals[idx + 1]


@dataclass(frozen=True)
class Chirp:
    """A swept sine from f0 to f1 over ``duration`` (then held at f1's phase rate)."""

    amplitude: float
    f0: float
    f1: float
    duration: float
    method: str = "linear"  # or "log"

    def __call__(self, t: np.ndarray) -> np.ndarray:
        tc = np.minimum(t, self.duration)
        if self.method == "linear":
            k = (self.f1 - self.f0) / self.duration
            phase = 2.0 * math.pi * (self.f0 * tc + 0.5 * k * tc**2)
        else:
            r = (self.f1 / self.f0) ** (1.0 / self.duration)
            phase = 2.0 * math.pi * self.f0 * (r**tc - 1.0) / math.log(r)
        phase = phase + 2.0 * math.pi * self.f1 * (t - tc)
        return self.amplitude * np.sin(phase)


@dataclass(frozen=True)
class Table:
    """A rate table log: linear interpolation of (time, rate) samples, held at the ends."""

    time: np.ndarray
    rate: np.ndarray
    source: str = ""

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return np.interp(t, self.time, self.rate)

    def __hash__(self) -> int:  # arrays are not hashable; identity is enough
        return id(self)


def load_table(path: str | Path, column: str | int = 1, units: str = "rad/s") -> Table:
    """Read a rate-table CSV: a header row, a time column (s) first, rate columns after.

    Bad content (a text cell, NaN, a ragged row, time not strictly increasing)
    is BadInput naming the file and line.
    """
    path = Path(input_file(path, "stimulus table"))
    scale = _unit_scale(units, f"{path}: units")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as e:
        raise BadInput(f"{path}: cannot read stimulus table ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise BadInput(f"{path}: byte {e.start}: not UTF-8 text") from None
    lines = text.splitlines()
    if not lines:
        raise BadInput(f"{path}: empty stimulus table")
    header = [h.strip() for h in lines[0].split(",")]
    if isinstance(column, str):
        if column not in header:
            raise BadInput(f"{path}: line 1: no column {column!r} (columns: {', '.join(header)})")
        col = header.index(column)
    else:
        col = int(column)
        if not 0 < col < len(header):
            raise BadInput(f"{path}: line 1: column index {col} out of range 1..{len(header) - 1}")
    rows = []
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        cells = line.split(",")
        if len(cells) != len(header):
            raise BadInput(f"{path}: line {lineno}: {len(cells)} cells, header has {len(header)}")
        try:
            t, v = float(cells[0]), float(cells[col])
        except ValueError:
            raise BadInput(f"{path}: line {lineno}: not a number: {line.strip()!r}") from None
        if not (math.isfinite(t) and math.isfinite(v)):
            raise BadInput(f"{path}: line {lineno}: NaN or infinite value: {line.strip()!r}")
        if abs(v * scale) > MAX_RATE:
            raise BadInput(f"{path}: line {lineno}: rate {v!r} {units} is beyond ±{MAX_RATE:g} rad/s")
        if rows and t <= rows[-1][0]:
            raise BadInput(f"{path}: line {lineno}: time {t!r} is not after the previous {rows[-1][0]!r}")
        rows.append((t, v))
    if len(rows) < 2:
        raise BadInput(f"{path}: a stimulus table needs at least two rows, found {len(rows)}")
    arr = np.array(rows)
    return Table(arr[:, 0], arr[:, 1] * scale, str(path))


def _unit_scale(units: str, where: str) -> float:
    if units not in _UNITS:
        raise BadInput(f"{where}: unknown units {units!r} (expected one of {', '.join(_UNITS)})")
    return _UNITS[units]


def _number(cfg: dict, key: str, where: str, default=None, positive=False, limit: float | None = None) -> float:
    """A finite number (> 0 with ``positive``; |v| <= ``limit`` when given)."""
    if key not in cfg:
        if default is None:
            raise BadInput(f"{where}.{key}: missing (a number is required)")
        return default
    v = cfg[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise BadInput(f"{where}.{key}: expected a finite number, got {v!r}")
    if positive and v <= 0:
        raise BadInput(f"{where}.{key}: must be > 0, got {v!r}")
    if limit is not None and abs(v) > limit:
        raise BadInput(f"{where}.{key}: must be within ±{limit:g}, got {v!r}")
    return float(v)


def _rate(cfg: dict, key: str, where: str, scale: float, default=None) -> float:
    """A rate in rad/s (``scale`` converts the table's units), at most :data:`MAX_RATE`."""
    v = scale * _number(cfg, key, where, default)
    if abs(v) > MAX_RATE:
        raise BadInput(f"{where}.{key}: {cfg[key]!r} is beyond ±{MAX_RATE:g} rad/s")
    return v


_KEYS = {
    "constant": {"value"},
    "sine": {"amplitude", "frequency", "phase", "offset"},
    "steps": {"times", "values"},
    "chirp": {"amplitude", "f0", "f1", "duration", "method"},
    "table": {"file", "column"},
}


def from_config(cfg: dict | float | int, where: str = "stimulus", base_dir: Path | None = None):
    """A profile from a config table (or a bare number: a constant rate in rad/s)."""
    if isinstance(cfg, (int, float)) and not isinstance(cfg, bool):
        if not math.isfinite(cfg) or abs(cfg) > MAX_RATE:
            raise BadInput(f"{where}: expected a finite rate within ±{MAX_RATE:g} rad/s, got {cfg!r}")
        return Constant(float(cfg))
    if not isinstance(cfg, dict):
        raise BadInput(f"{where}: expected a table like {{type = \"sine\", ...}} or a number, got {cfg!r}")
    kind = cfg.get("type")
    if kind not in _KEYS:
        raise BadInput(f"{where}.type: unknown stimulus type {kind!r} (expected one of {', '.join(_KEYS)})")
    unknown = set(cfg) - _KEYS[kind] - {"type", "units"}
    if unknown:
        raise BadInput(f"{where}.{sorted(unknown)[0]}: unknown key for a {kind} stimulus "
                       f"(known: {', '.join(sorted(_KEYS[kind] | {'units'}))})")
    units = cfg.get("units", "rad/s")
    if kind == "table":
        if "file" not in cfg or not isinstance(cfg["file"], str):
            raise BadInput(f"{where}.file: missing (the path of a rate-table CSV)")
        path = Path(cfg["file"])
        if base_dir is not None and not path.is_absolute():
            path = base_dir / path
        return load_table(path, cfg.get("column", 1), units)
    s = _unit_scale(units, f"{where}.units")
    if kind == "constant":
        return Constant(_rate(cfg, "value", where, s))
    if kind == "sine":
        return Sine(_rate(cfg, "amplitude", where, s),
                    _number(cfg, "frequency", where, positive=True, limit=MAX_FREQUENCY),
                    _number(cfg, "phase", where, 0.0, limit=1e6), _rate(cfg, "offset", where, s, 0.0))
    if kind == "steps":
        times, values = cfg.get("times"), cfg.get("values")
        if not isinstance(times, list) or not isinstance(values, list) or len(times) != len(values) or not times:
            raise BadInput(f"{where}: steps need lists 'times' and 'values' of the same non-zero length")
        for key, seq in (("times", times), ("values", values)):
            for i, v in enumerate(seq):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise BadInput(f"{where}.{key}[{i}]: expected a finite number, got {v!r}")
                if key == "values" and abs(s * v) > MAX_RATE:
                    raise BadInput(f"{where}.values[{i}]: {v!r} is beyond ±{MAX_RATE:g} rad/s")
        if any(b <= a for a, b in zip(times, times[1:])):
            raise BadInput(f"{where}.times: must be strictly increasing, got {times!r}")
        return Steps(tuple(float(t) for t in times), tuple(s * float(v) for v in values))
    method = cfg.get("method", "linear")
    if method not in ("linear", "log"):
        raise BadInput(f"{where}.method: expected 'linear' or 'log', got {method!r}")
    f0 = _number(cfg, "f0", where, positive=True, limit=MAX_FREQUENCY)
    f1 = _number(cfg, "f1", where, positive=True, limit=MAX_FREQUENCY)
    duration = _number(cfg, "duration", where, positive=True)
    if duration < 1e-6 or duration > 1e9:
        raise BadInput(f"{where}.duration: must be within 1e-06 .. 1e+09 s, got {duration!r}")
    return Chirp(_rate(cfg, "amplitude", where, s), f0, f1, duration, method)


@dataclass(frozen=True)
class Stimulus:
    """Ω(t) for the three axes; evaluates to float64[3, T]."""

    x: object = Constant()
    y: object = Constant()
    z: object = Constant()

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return np.stack([self.x(t), self.y(t), self.z(t)])

    def axis_profile(self, i: int):
        """The profile of axis row ``i`` (0 = x, 1 = y, 2 = z)."""
        return (self.x, self.y, self.z)[i]

    @classmethod
    def from_config(cls, cfg: dict, where: str = "stimulus", base_dir: Path | None = None) -> "Stimulus":
        """``{x = {...}, y = ..., z = ...}``; a missing axis is at rest."""
        if not isinstance(cfg, dict):
            raise BadInput(f"{where}: expected a table with keys x, y, z")
        unknown = set(cfg) - set(AXES)
        if unknown:
            raise BadInput(f"{where}.{sorted(unknown)[0]}: unknown axis (expected x, y or z)")
        return cls(**{ax: from_config(cfg[ax], f"{where}.{ax}", base_dir) for ax in AXES if ax in cfg})
