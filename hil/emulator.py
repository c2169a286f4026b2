"""An emulated gyro array: truth model + sensor error model on a virtual clock.

This is the sample source behind ``hil simulate``, the emulated chips of
``drivers.emulated`` and the serial emulator: N gyros × the scenario's axes,
one channel per gyro axis (``g00.z``), producing :class:`~hil.block.SampleBlock`
s and the true rate Ω at the same instants.

Sample k (``seq`` k) is the model output after k + 1 sample periods, at
t = (k + 1)/rate; its timestamp in ns is rounded from that.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from fractions import Fraction

import numpy as np

from hil.block import STATES_SUFFIX, SampleBlock
from hil.errormodel import ErrorProcess
from hil.errors import BadInput
from hil.model import GyroParams, TruthModel, param_matrix, scale_factor
from hil.protocols import Source
from hil.scenario import Scenario
from hil.shaping import HeldOutput
from hil.stimulus import AXES

#: Gyros up to which an emulated array writes one ``device`` metadata record each.
MAX_DEVICE_RECORDS = 256


@dataclass(frozen=True)
class Truth:
    """True rate at the sample instants: t_ns int64[n], omega float64[n, 3] (x, y, z)."""

    t_ns: np.ndarray
    omega: np.ndarray
    states: np.ndarray | None = None  # float64[n, 9, C] truth-model states, if asked


def channel_names(gyros: int, axes: tuple[str, ...]) -> tuple[str, ...]:
    width = max(2, len(str(gyros - 1)))
    return tuple(f"g{i:0{width}d}.{a}" for i in range(gyros) for a in axes)


def _spread_params(base: GyroParams, spread: tuple[tuple[str, float], ...], channels: int,
                   rng: np.random.Generator) -> list[GyroParams] | GyroParams:
    if not spread:
        return base
    draws = {k: 1.0 + s * rng.standard_normal(channels) for k, s in spread}
    return [base.replace(**{k: getattr(base, k) * float(d[c]) for k, d in draws.items()})
            for c in range(channels)]


class EmulatedArray:
    """The scenario's array, advanced block by block on a virtual clock.

    ``gyros`` overrides the scenario's count; ``seed`` fixes every random draw
    (manufacturing spread, constant errors, noise): the same scenario, count and
    seed give the same bits whatever the block sizes read.
    """

    def __init__(self, scenario: Scenario, *, gyros: int | None = None, seed: int = 0,
                 array: str | None = None) -> None:
        self.scenario = sc = scenario
        self.gyros = int(gyros if gyros is not None else sc.gyros)
        sc.check_fits(self.gyros)
        self.channels = channel_names(self.gyros, sc.axes)
        self.array = array or sc.name
        C = len(self.channels)
        self.axis = np.array([AXES.index(ch.rsplit(".", 1)[1]) for ch in self.channels], np.int64)
        spread_ss, error_ss, fault_ss = np.random.SeedSequence(seed).spawn(3)
        self.params = _spread_params(sc.params, sc.spread, C, np.random.default_rng(spread_ss))
        # Channels with the same coefficients and the same axis have the same
        # truth output: integrate each distinct one once (without spread, an
        # array of N gyros costs one truth channel per axis).
        P = param_matrix(self.params, C)
        key = np.vstack([P, self.axis[None, :].astype(np.float64)])
        uniq, self._truth_col = np.unique(key.T, axis=0, return_inverse=True)
        self._truth_col = self._truth_col.reshape(-1)
        first = np.array([int(np.flatnonzero(self._truth_col == u)[0]) for u in range(uniq.shape[0])])
        plist = self.params if isinstance(self.params, list) else None
        # [shaping]: the part samples its input at the filter's rate, filters, decimates
        # and holds (hil.shaping.HeldOutput); truth and errors are made at that rate
        self._held = None if sc.shaping is None else HeldOutput(sc.shaping, sc.sample_rate, C)
        made_at = sc.sample_rate if self._held is None else sc.shaping.rate_hz
        self.model = TruthModel([plist[i] for i in first] if plist else self.params, made_at,
                                channels=None if plist else first.size, axis=self.axis[first],
                                internal_rate=sc.internal_rate)
        self.errors = ErrorProcess(sc.errors if self._held is None else replace(sc.errors, lsb=0.0), C,
                                   made_at, seed=error_ss, axis=self.axis)
        # Per-channel scale factor (manufacturing spread changes S).
        plist = self.params if isinstance(self.params, list) else [self.params]
        s = np.array([scale_factor(p, sc.sample_rate, sc.internal_rate) for p in plist])
        self.S = np.broadcast_to(s, (C,)).copy()
        if not np.all(np.isfinite(self.S)) or np.any(np.abs(self.S) < 1e-9):
            raise BadInput(f"{sc.source}: [model]/[spread]: the gyro's scale factor S is "
                           f"{float(np.min(np.abs(self.S))):.3g}; a rate cannot be read from z "
                           "(check A, c0, T0 and the drive/sense coefficients)")
        self.units = "z" if sc.output == "z" else "rad/s"
        self.sample_rate = sc.sample_rate
        self.seq = 0
        # one random stream per fault: the draws of one never shift another's with the block size
        self._faults = [(self._fault_column(f), f, np.random.default_rng(ss))
                        for f, ss in zip(sc.faults, fault_ss.spawn(len(sc.faults)))]
        self._stuck = {}
        self._last = np.zeros(C)  # last output of the previous block (a stuck fault at a block edge)

    def _fault_column(self, fault) -> int:
        if isinstance(fault.channel, int):
            if not 0 <= fault.channel < len(self.channels):
                raise BadInput(f"{self.scenario.source}: faults: channel index {fault.channel} out of range "
                               f"0..{len(self.channels) - 1}")
            return fault.channel
        if fault.channel not in self.channels:
            raise BadInput(f"{self.scenario.source}: faults: no channel {fault.channel!r}")
        return self.channels.index(fault.channel)

    def _apply_faults(self, values: np.ndarray, t: np.ndarray) -> None:
        """Stuck output (the last value before ``start`` repeats), random spikes, bias steps,
        ramps and added noise, in place, while ``start <= t < stop``.

        Every block draws the same number of random values whether a fault is
        active or not, so the result does not depend on the block sizes."""
        for col, f, rng in self._faults:
            active = (t >= f.start) & (t < f.stop)
            if f.kind == "stuck":
                if col not in self._stuck and active.any():
                    first = int(np.argmax(active))
                    self._stuck[col] = values[first - 1, col] if first > 0 else self._last[col]
                if col in self._stuck:
                    values[active, col] = self._stuck[col]
            elif f.kind == "spikes":
                u = rng.random((t.shape[0], 2))
                hits = active & (u[:, 0] < f.rate / self.sample_rate)
                values[hits, col] += f.amplitude * np.where(u[hits, 1] < 0.5, -1.0, 1.0)
            elif f.kind == "noisy":
                values[:, col] += np.where(active, f.amplitude * rng.standard_normal(t.shape[0]), 0.0)
            else:  # bias-step, drift (amplitude per second since the start)
                step = f.amplitude if f.kind == "bias-step" else f.amplitude * (t - f.start)
                values[:, col] += np.where(active, step, 0.0)
        self._last = values[-1].copy()

    @property
    def nominal_S(self) -> float:
        return scale_factor(self.scenario.params, self.sample_rate, self.scenario.internal_rate)

    def t_ns(self, seq: np.ndarray) -> np.ndarray:
        return np.round((seq + 1) * (1e9 / self.sample_rate)).astype(np.int64)

    def read(self, n: int, *, states: bool = False, recv_ns: int = 0) -> tuple[SampleBlock, Truth]:
        """The next ``n`` samples of every channel, and the truth at the same instants."""
        seq = np.arange(self.seq, self.seq + n, dtype=np.int64)
        r = 1 if self._held is None else self._held.ratio
        out = self.model.advance(n * r, self.scenario.stimulus, states=states)
        z, xs = out if states else (out, None)
        if xs is not None and r > 1:
            xs = xs[r - 1::r]   # the states at the sample instants
        z = z[:, self._truth_col]
        if xs is not None:
            xs = xs[:, :, self._truth_col]
        base = z if self.units == "z" else z / self.S
        if self._held is None:
            values = self.errors.apply(base)
        else:
            values = self._held.process(self.errors.apply(base))
        t = (seq + 1) / self.sample_rate
        if self._faults:
            self._apply_faults(values, t)
        raw = None
        lsb = self.scenario.errors.lsb
        if lsb > 0:
            raw = np.clip(np.round(values / lsb), -2**31, 2**31 - 1).astype(np.int32)
        t_ns = self.t_ns(seq)
        truth = Truth(t_ns, self.scenario.stimulus(t).T.copy(), xs)
        self.seq += n
        block = SampleBlock.from_values(self.array, self.channels, t_ns, values, raw=raw, seq=seq,
                                        recv_ns=recv_ns, units=self.units)
        return block, truth


class ArraySource(Source):
    """An :class:`EmulatedArray` as a recorder source (no transport).

    ``poll(now_ns)`` returns every sample whose time is ≤ now_ns, with the true
    rate Ω at the same instants kept for :meth:`take_truth` (the recorder logs
    it on /truth). ``states=True`` also returns the truth model's nine states
    per channel as a block of the array ``<array>/states`` (x1..x9 × channels).
    """

    def __init__(self, emu: EmulatedArray, *, states: bool = False) -> None:
        self.emu = emu
        self.name = emu.array
        self.states = bool(states)
        self.truth: list[Truth] = []
        r = Fraction(emu.sample_rate).limit_denominator(1000)
        self._rate_num, self._rate_den = r.numerator, r.denominator

    def devices(self) -> list[dict]:
        """One record per gyro; none beyond MAX_DEVICE_RECORDS gyros (the metadata would outweigh the data)."""
        if self.emu.gyros > MAX_DEVICE_RECORDS:
            return []
        return [{"name": f"g{i:02d}", "part": "emulated-vibratory", "bus": "none",
                 "channels": [c for c in self.emu.channels if c.startswith(f"g{i:02d}.")]}
                for i in range(self.emu.gyros)]

    def due(self, now_ns: int) -> int:
        """Samples not yet read whose time t_k = (k + 1)/rate is ≤ ``now_ns``."""
        return now_ns * self._rate_num // (self._rate_den * 1_000_000_000) - self.emu.seq

    def end_ns(self, n: int) -> int:
        """The first instant at which ``n`` samples are due (poll up to it to read exactly n)."""
        return -(-n * self._rate_den * 1_000_000_000 // self._rate_num)

    def poll(self, now_ns: int):
        n_due = self.due(now_ns)
        if n_due <= 0:
            return [], []
        block, truth = self.emu.read(n_due, states=self.states, recv_ns=0)
        self.truth.append(truth)
        if not self.states:
            return [block], []
        xs = truth.states  # [n, 9, C]
        n, _, C = xs.shape
        names = [f"{ch}.x{i + 1}" for i in range(9) for ch in self.emu.channels]
        states = SampleBlock.from_values(f"{self.emu.array}{STATES_SUFFIX}", names, truth.t_ns,
                                         xs.reshape(n, 9 * C), seq=block.seq, units="z")
        return [block, states], []

    def take_truth(self) -> list[Truth]:
        out, self.truth = self.truth, []
        return out

    def close(self) -> None:
        pass
