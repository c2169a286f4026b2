"""``hil simulate``: record an emulated array with no transport, on a virtual clock.

The scenario's array (hil.emulator) is advanced block by block and every block
is logged with the true rate Ω beside it (and, if asked, the truth model's
states, for plotting the EKF against them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.block import STATES_SUFFIX
from hil.emulator import EmulatedArray
from hil.errors import BadInput
from hil.log import LogWriter
from hil.paths import csv_rows
from hil.progress import Progress
from hil.scenario import Scenario

#: Samples per simulated block: 0.1 s of data, but at least 2000 samples so a
#: low-rate array is not advanced one sample per Python call.
BLOCK_SECONDS = 0.1
BLOCK_MIN_SAMPLES = 2000


@dataclass(frozen=True)
class SimulationResult:
    path: str
    samples: int
    channels: tuple[str, ...]
    duration: float
    scale_factor: float

    def summary(self) -> dict:
        return {"path": self.path, "samples": self.samples, "channels": list(self.channels),
                "duration_s": self.duration, "scale_factor": self.scale_factor}


def simulate(scenario: Scenario, duration: float, out: str | Path, *, gyros: int | None = None,
             seed: int = 0, states: bool = False, progress: bool | None = None) -> SimulationResult:
    """Emulate ``duration`` seconds of the scenario's array into ``out``.

    ``out`` ending in ``.mcap`` is a gyrobench log (docs/log-format.md);
    ending in ``.csv`` it is a table with columns ``t_ns``, ``truth_<axis>`` (rad/s)
    for the scenario's axes, one column per channel (its units: rad/s or z) and,
    for demodulator output, one ``<channel>/S`` column per channel (Ω̂ = z/S).
    """
    suffix = Path(out).suffix.lower()
    if suffix not in (".mcap", ".csv"):
        raise BadInput(f"{out}: output must end in .mcap or .csv")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise BadInput(f"duration must be a positive number of seconds, got {duration!r}")
    if gyros is not None and gyros < 1:
        raise BadInput(f"--channels must be at least 1, got {gyros}")
    scenario.check_fits(gyros, max(BLOCK_MIN_SAMPLES, int(round(BLOCK_SECONDS * scenario.sample_rate))))
    emu = EmulatedArray(scenario, gyros=gyros, seed=seed)
    n_total = int(round(duration * emu.sample_rate))
    if n_total < 1:
        raise BadInput(f"duration {duration} s is shorter than one sample at {emu.sample_rate} Hz")
    per_block = max(BLOCK_MIN_SAMPLES, int(round(BLOCK_SECONDS * emu.sample_rate)))
    devices = [{"name": f"g{i:02d}", "part": "emulated-vibratory", "bus": "none",
                "channels": [c for c in emu.channels if c.startswith(f"g{i:02d}.")]}
               for i in range(emu.gyros)] if emu.gyros <= 256 else []
    meta = {"simulation": {"scenario": scenario.name, "seed": str(seed), "gyros": str(emu.gyros),
                           "sample_rate_hz": repr(emu.sample_rate), "output": scenario.output,
                           "scale_factor": repr(emu.nominal_S), "settle_s": repr(scenario.settle),
                           "clock": "virtual"}}
    sink = (LogWriter(out, config_toml=scenario.text or None, config_name="scenario.toml",
                      devices=devices, metadata=meta) if suffix == ".mcap" else _CsvSink(out, emu))
    with sink as log, Progress(n_total, f"simulate {scenario.name}", " samples", enabled=progress) as bar:
        done = 0
        while done < n_total:
            n = min(per_block, n_total - done)
            block, truth = emu.read(n, states=states)
            log.write_block(block)
            log.write_truth(truth.t_ns, truth.omega, axes=("x", "y", "z"))
            if states and suffix == ".mcap":
                _write_states(log, emu, truth, block.seq)
            done += n
            bar.update(n)
    return SimulationResult(str(out), n_total, emu.channels, n_total / emu.sample_rate, emu.nominal_S)


def _write_states(log: LogWriter, emu: EmulatedArray, truth, seq: np.ndarray) -> None:
    """Truth-model states as one sample array per state (x1..x9 × channels)."""
    xs = truth.states  # [n, 9, C]
    n, _, C = xs.shape
    names = [f"{ch}.x{i + 1}" for i in range(9) for ch in emu.channels]
    log.write_samples(f"{emu.array}{STATES_SUFFIX}", names, truth.t_ns,
                      np.ascontiguousarray(xs.reshape(n, 9 * C)), seq=seq, units="z")


class _CsvSink:
    """The CSV layout of :func:`simulate` (one row per sample instant)."""

    def __init__(self, path: str | Path, emu: EmulatedArray) -> None:
        from hil.stimulus import AXES

        self.emu = emu
        self.axes = [AXES.index(a) for a in emu.scenario.axes]
        self.f = open(path, "w", encoding="utf-8", newline="")
        cols = ["t_ns"] + [f"truth_{AXES[i]}" for i in self.axes] + list(emu.channels)
        if emu.units == "z":
            cols += [f"{ch}/S" for ch in emu.channels]
        self.f.write(f"# gyrobench simulate: scenario {emu.scenario.name}, units {emu.units}, "
                     f"S = {emu.nominal_S!r}\n" + ",".join(cols) + "\n")
        self._pending = None

    def write_block(self, block) -> None:
        self._pending = block

    def write_truth(self, t_ns, omega, axes=None) -> None:
        block = self._pending
        cols = [omega[:, self.axes], block.values]
        if self.emu.units == "z":
            cols.append(block.values / self.emu.S)
        self.f.write(csv_rows(t_ns, np.hstack(cols)))

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.f.close()
