"""Emulation scenarios: an array of emulated gyros, its stimulus and error model.

A scenario is a TOML file (the built-in ones live in ``hil/scenarios/`` and can
be copied and edited):

    [array]      name, gyros, axes, sample_rate, output ("z" or "rate"), internal_rate
    [stimulus]   x/y/z rate profiles (hil.stimulus)
    [errors]     sensor error model (hil.errormodel.ErrorModel fields)
    [model]      overrides of the truth-model coefficients (hil.model.GyroParams)
    [spread]     relative 1-σ manufacturing spread of coefficients, per channel
    [analysis]   settle: seconds excluded from MSE figures
    [[faults]]   channel faults of the emulated array: {channel = 3 (index) or
                 "g03.z", kind = "stuck" | "spikes" | "bias-step" | "drift" |
                 "noisy", start = s, stop = s (default: never), rate = spikes/s,
                 amplitude = output units (spike height, step, added noise σ;
                 for "drift" output units per second)}
    [fdi]        fault detection settings (fusion.fdi.FDISettings fields)
    [shaping]    output chain of a digital part (hil.shaping.HeldOutput): the
                 error-laden rate is made at ``rate`` Hz (an integer multiple of
                 sample_rate), low-passed (Butterworth of ``order`` at
                 ``bandwidth`` Hz), decimated to ``odr`` Hz, quantised to
                 [errors].lsb and held: the host reads each ODR update
                 sample_rate/odr times (sample-and-hold)
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

from hil.config import Section, check_memory, load_toml, tomllib
from hil.errormodel import ErrorModel
from hil.errors import BadInput
from hil.model import DEFAULT_INTERNAL_RATE, GyroParams
from hil.shaping import HeldOutput, Shaping
from hil.stimulus import AXES, Stimulus
from hil.units import MAX_DURATION

#: Bounds of [array] rates, Hz: the RK4 truth model needs the internal step far
#: below the 3 kHz carrier and a finite number of steps per sample.
MAX_SAMPLE_RATE = 1.0e7
MAX_INTERNAL_RATE = 1.0e8
#: Per-channel bytes an emulated array holds whatever the block size (name,
#: coefficients, constant errors, states), and per channel and sample beyond the
#: error model's draws (truth output, base signal, values, raw and status).
_CHANNEL_BYTES = 400
_SAMPLE_BYTES = 8 * 6

_TOP = {"array", "stimulus", "errors", "model", "spread", "analysis", "faults", "fdi", "shaping"}
_SHAPING = {"rate", "bandwidth", "order", "odr"}
_FAULT_KINDS = ("stuck", "spikes", "bias-step", "drift", "noisy")


@dataclass(frozen=True)
class ChannelFault:
    """A fault of one emulated channel from ``start`` to ``stop`` s: output frozen ("stuck"),
    random spikes, a bias step, a bias ramp ("drift", amplitude per second) or added
    white noise of σ = amplitude ("noisy")."""

    channel: int | str
    kind: str
    start: float = 0.0
    rate: float = 10.0  # spikes per second
    amplitude: float = 1.0
    stop: float = float("inf")

    @classmethod
    def from_dict(cls, d: dict, where: str) -> "ChannelFault":
        sec = Section(d, where, {"channel", "kind", "start", "rate", "amplitude", "stop"})
        ch = d.get("channel")
        if isinstance(ch, bool) or not isinstance(ch, (int, str)):
            raise BadInput(f"{where}.channel: expected a channel index or name, got {ch!r}")
        start = sec.number("start", 0.0, minimum=0.0)
        stop = sec.number("stop", float("inf"), minimum=0.0)
        if stop <= start:
            raise BadInput(f"{where}.stop: must be after start ({start!r}), got {stop!r}")
        return cls(ch, sec.string("kind", choices=_FAULT_KINDS), start,
                   sec.number("rate", 10.0, positive=True), sec.number("amplitude", 1.0), stop)
_ARRAY = {"name", "gyros", "axes", "sample_rate", "output", "internal_rate"}


@dataclass(frozen=True)
class Scenario:
    name: str
    gyros: int = 16
    axes: tuple[str, ...] = ("z",)
    sample_rate: float = 20_000.0
    output: str = "z"
    internal_rate: float = DEFAULT_INTERNAL_RATE
    stimulus: Stimulus = field(default_factory=Stimulus)
    errors: ErrorModel = field(default_factory=ErrorModel)
    params: GyroParams = field(default_factory=GyroParams)
    spread: tuple[tuple[str, float], ...] = ()
    settle: float = 0.0
    faults: tuple[ChannelFault, ...] = ()
    fdi: tuple[tuple[str, float], ...] = ()  # [fdi] settings (fusion.fdi.FDISettings fields, checked there)
    shaping: Shaping | None = None  # [shaping]: output chain (filter, ODR, LSB, hold); None = none
    source: str = ""
    text: str = ""  # the TOML the scenario came from (logged as an attachment)

    def with_changes(self, **changes) -> "Scenario":
        """A copy with some fields replaced (e.g. ``errors=...`` for a sweep over ρ)."""
        return replace(self, **changes)

    @classmethod
    def from_dict(cls, data: dict, where: str, base_dir: Path | None = None, text: str = "") -> "Scenario":
        top = Section(data, where, _TOP)
        arr = top.table("array", _ARRAY)
        axes = arr.data.get("axes", ["z"])
        if not isinstance(axes, list) or not axes or any(a not in AXES for a in axes) or len(set(axes)) != len(axes):
            raise BadInput(f"{where}.array.axes: expected a list of distinct axes from x, y, z, got {axes!r}")
        model = top.table("model")
        params = GyroParams().replace(**model.data) if model.data else GyroParams()
        for key in model.data:
            # the three pairs s² + k1 s + k0 are stable only for k1, k0 > 0 (Routh–Hurwitz);
            # A, w0 and T0 are magnitudes: a negative one flips the sign of S
            model.number(key, positive=True)
        spread = top.table("spread", set(GyroParams.names()))
        spreads = tuple((k, spread.number(k, minimum=0.0)) for k in spread.data)
        analysis = top.table("analysis", {"settle"})
        faults = top.data.get("faults", [])
        if not isinstance(faults, list):
            raise BadInput(f"{where}.faults: expected an array of tables ([[faults]])")
        return cls(
            name=arr.string("name", where.rsplit("/", 1)[-1].removesuffix(".toml")),
            gyros=arr.number("gyros", 16, integer=True, minimum=1),
            axes=tuple(axes),
            sample_rate=_rate(arr, "sample_rate", 20_000.0, MAX_SAMPLE_RATE),
            output=arr.string("output", "z", choices=("z", "rate")),
            internal_rate=_rate(arr, "internal_rate", DEFAULT_INTERNAL_RATE, MAX_INTERNAL_RATE),
            stimulus=Stimulus.from_config(top.data.get("stimulus", {}), f"{where}.stimulus", base_dir),
            errors=ErrorModel.from_config(top.data.get("errors", {}), f"{where}.errors"),
            params=params,
            spread=spreads,
            settle=_settle(analysis),
            faults=tuple(ChannelFault.from_dict(f, f"{where}.faults[{i}]") for i, f in enumerate(faults)),
            fdi=tuple(top.table("fdi").data.items()),
            shaping=_shaping(top, where, arr),
            source=where,
            text=text,
        )


    def memory_bytes(self, gyros: int | None = None, rows: int = 1) -> int:
        """Estimated bytes to emulate ``gyros`` of this array ``rows`` samples at a time."""
        channels = (self.gyros if gyros is None else int(gyros)) * len(self.axes)
        return channels * (_CHANNEL_BYTES + 16 * self.errors.processes()
                           + int(rows) * (_SAMPLE_BYTES + self.errors.bytes_per_sample()))

    def check_fits(self, gyros: int | None = None, rows: int = 1, what: str | None = None) -> None:
        """Refuse up front an array that cannot fit in memory, naming the estimate."""
        n = self.gyros if gyros is None else int(gyros)
        check_memory(self.memory_bytes(n, rows),
                     what or f"{self.source or self.name}: {n} gyros × {len(self.axes)} axes, {rows} samples a block")


def _shaping(top: Section, where: str, arr: Section) -> Shaping | None:
    """The [shaping] table as a Shaping at the filter's rate (None when absent)."""
    if "shaping" not in top.data:
        return None
    sec = top.table("shaping", _SHAPING)
    sample_rate = _rate(arr, "sample_rate", 20_000.0, MAX_SAMPLE_RATE)
    rate = _rate(sec, "rate", sample_rate, MAX_SAMPLE_RATE)
    odr = _rate(sec, "odr", sample_rate, MAX_SAMPLE_RATE)
    bw = sec.number("bandwidth", 0.0, positive=True) if "bandwidth" in sec.data else None
    dec = rate / odr
    if not (dec >= 1 and abs(dec - round(dec)) < 1e-9):
        raise BadInput(f"{where}.shaping.odr: {odr:g} Hz must divide the filter's rate {rate:g} Hz")
    lsb = ErrorModel.from_config(top.data.get("errors", {}), f"{where}.errors").lsb
    sh = Shaping(rate_hz=rate, bandwidth_hz=bw, order=sec.number("order", 1, integer=True, minimum=1),
                 decimation=int(round(dec)), lsb=lsb)
    HeldOutput(sh, sample_rate, 1, where=f"{where}.shaping")     # checks the rates fit together
    return sh


def _settle(sec: Section) -> float:
    v = sec.number("settle", 0.0, minimum=0.0)
    if v > MAX_DURATION:
        raise BadInput(f"{sec.where}.settle: must be <= {MAX_DURATION:.0f} s, got {v!r}")
    return v


def _rate(sec: Section, key: str, default: float, limit: float) -> float:
    v = sec.number(key, default, positive=True)
    if v > limit:
        raise BadInput(f"{sec.where}.{key}: must be <= {limit:g} Hz, got {v!r}")
    return v


def builtin_names() -> list[str]:
    return sorted(p.name.removesuffix(".toml") for p in resources.files("hil.scenarios").iterdir()
                  if p.name.endswith(".toml"))


def load_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a scenario TOML file by path."""
    if name_or_path in builtin_names():
        res = resources.files("hil.scenarios") / f"{name_or_path}.toml"
        text = res.read_text()
        return Scenario.from_dict(tomllib.loads(text), f"scenario {name_or_path}", text=text)
    path = Path(name_or_path)
    if path.suffix != ".toml" and not path.exists():
        raise BadInput(f"unknown scenario {name_or_path!r} (built-in: {', '.join(builtin_names())}; "
                       "or the path of a scenario .toml)")
    data = load_toml(path)
    return Scenario.from_dict(data, str(path), path.parent, text=path.read_text())
