"""Typed run metadata: what a log says about how it was made (docs/log-format.md, "Run metadata").

MCAP metadata records are maps of strings. :class:`RunMetadata` is the one place
that turns the recording, simulation and bench facts into those records
(:meth:`RunMetadata.records`) and back (:meth:`RunMetadata.from_records`), so
no caller formats or parses the strings itself.

Records (each optional):

``recording``   ``clock`` (virtual | real), ``duration_s`` — every log the recorder writes
``simulation``  ``scenario``, ``seed``, ``gyros``, ``sample_rate_hz``, ``output``,
                ``scale_factor`` (the emulated gyros' nominal S), ``settle_s``
                — logs of emulated arrays (``hil simulate``, ``hil demo``)
``bench``       ``clock``, ``sources`` (comma-separated) — ``hil record``
``emulation``   the truth model behind an emulated bench (free-form keys)
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Iterable, Mapping


def _text(v) -> str:
    # floats round-trip exactly through repr; ints and strings as they are
    return repr(float(v)) if isinstance(v, float) else str(v)


def _to_map(obj) -> dict[str, str]:
    out = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if v is None:
            continue
        out[f.name] = ",".join(map(str, v)) if isinstance(v, tuple) else _text(v)
    return out


@dataclass(frozen=True)
class Recording:
    """How the recorder ran: its clock kind and the requested duration."""

    clock: str
    duration_s: float

    @classmethod
    def parse(cls, d: Mapping[str, str]) -> "Recording":
        return cls(d.get("clock", ""), float(d.get("duration_s", "nan")))


@dataclass(frozen=True)
class Simulation:
    """The emulated array behind a log (hil.emulator.EmulatedArray)."""

    scenario: str
    seed: int
    gyros: int | None = None
    sample_rate_hz: float | None = None
    output: str | None = None  # "z" or "rate"
    scale_factor: float | None = None  # the gyros' nominal S: Ω̂ = z/S
    settle_s: float = 0.0  # left out of MSE figures

    @classmethod
    def parse(cls, d: Mapping[str, str]) -> "Simulation":
        def opt(key, conv):
            return conv(d[key]) if key in d else None

        return cls(d.get("scenario", ""), int(d.get("seed", "0")), opt("gyros", int),
                   opt("sample_rate_hz", float), d.get("output"), opt("scale_factor", float),
                   float(d.get("settle_s", "0")))


@dataclass(frozen=True)
class Bench:
    """The bench a recording came from: its clock kind and source names."""

    clock: str
    sources: tuple[str, ...] = ()

    @classmethod
    def parse(cls, d: Mapping[str, str]) -> "Bench":
        return cls(d.get("clock", ""), tuple(s for s in d.get("sources", "").split(",") if s))


_TYPES = {"recording": Recording, "simulation": Simulation, "bench": Bench}


@dataclass(frozen=True)
class RunMetadata:
    """The run records of a log; ``emulation`` keeps its keys as written."""

    recording: Recording | None = None
    simulation: Simulation | None = None
    bench: Bench | None = None
    emulation: Mapping[str, str] | None = field(default=None, compare=False)

    def records(self) -> dict[str, dict[str, str]]:
        """The metadata records, by name, in the order they are written."""
        out = {name: _to_map(getattr(self, name)) for name in _TYPES if getattr(self, name) is not None}
        if self.emulation is not None:
            out["emulation"] = {str(k): str(v) for k, v in self.emulation.items()}
        return out

    @classmethod
    def from_records(cls, records: Iterable[tuple[str, Mapping[str, str]]]) -> "RunMetadata":
        """From a log's metadata records (``LogReader.metadata()``): the first of each name."""
        found: dict = {}
        for name, d in records:
            if name in found:
                continue
            if name in _TYPES:
                found[name] = _TYPES[name].parse(d)
            elif name == "emulation":
                found[name] = dict(d)
        return cls(**found)

    @property
    def scale_factor(self) -> float | None:
        """The emulated gyros' S, if the log says (for averages of z)."""
        return self.simulation.scale_factor if self.simulation is not None else None

    @property
    def settle_ns(self) -> int:
        """The settling time left out of MSE figures, ns (0 when the log does not say)."""
        return int(self.simulation.settle_s * 1e9) if self.simulation is not None else 0


__all__ = ["Bench", "Recording", "RunMetadata", "Simulation"]
