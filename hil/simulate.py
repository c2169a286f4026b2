"""``hil simulate``: record an emulated array with no transport, on a virtual clock.

The scenario's array (hil.emulator) goes through the recorder as an
:class:`~hil.emulator.ArraySource`, like ``hil demo``: every block is logged
with the true rate Ω beside it (and, if asked, the truth model's states, for
plotting the EKF against them), with the ``recording`` and ``simulation`` run
metadata (hil.metadata).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.clock import VirtualClock
from hil.emulator import ArraySource, EmulatedArray
from hil.errors import BadInput
from hil.metadata import RunMetadata, Simulation
from hil.paths import check_output, csv_rows
from hil.progress import Progress
from hil.recorder import record
from hil.scenario import Scenario, load_scenario
from hil.stimulus import AXES

#: Samples per simulated block: 0.1 s of data, but at least 2000 samples so a
#: low-rate array is not advanced one sample per Python call.
BLOCK_SECONDS = 0.1
BLOCK_MIN_SAMPLES = 2000


@dataclass(frozen=True)
class SimulationResult:
    """What ``hil simulate`` wrote: the log's path, samples per channel, the channel
    names, the simulated seconds and the array's nominal scale factor S."""

    path: str
    samples: int  # per channel
    channels: tuple[str, ...]
    duration: float  # s
    scale_factor: float  # S, z per rad/s (DESIGN.md §3)

    def text(self) -> str:
        """The line ``hil simulate`` prints."""
        return (f"{self.path}: {len(self.channels)} channels × {self.samples} samples ({self.duration:g} s), "
                f"S = {self.scale_factor:.6f}")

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
    meta = RunMetadata(simulation=simulation_metadata(emu, seed))
    if suffix == ".mcap":
        # one poll per block of samples; the log re-blocks on its own time grid
        src = ArraySource(emu, states=states)
        tick_ns = int(round(per_block * 1e9 / emu.sample_rate))
        record([src], out, src.end_ns(n_total) / 1e9,
               clock=VirtualClock(tick_ns), config_text=scenario.text or None, config_name="scenario.toml",
               metadata=meta, progress=progress)
    else:
        _write_csv(out, emu, n_total, per_block, progress)
    return SimulationResult(str(out), n_total, emu.channels, n_total / emu.sample_rate, emu.nominal_S)


def run_simulate(scenario: str, duration: float, out: str | Path, **kw) -> SimulationResult:
    """``hil simulate``: the scenario by name or file, into a new file ``out`` (hil.paths.check_output)."""
    check_output(out, [scenario])
    return simulate(load_scenario(scenario), duration, out, **kw)


def simulation_metadata(emu: EmulatedArray, seed: int, *, settle_s: float | None = None) -> Simulation:
    """The ``simulation`` record of a log of ``emu`` (hil.metadata)."""
    sc = emu.scenario
    return Simulation(sc.name, int(seed), emu.gyros, float(emu.sample_rate), sc.output, float(emu.nominal_S),
                      float(sc.settle if settle_s is None else settle_s))


def _write_csv(out, emu: EmulatedArray, n_total: int, per_block: int, progress: bool | None) -> None:
    """The CSV table of :func:`simulate`: blocks read as the log's are, one row per sample instant."""
    with _CsvSink(out, emu) as sink, Progress(n_total, f"simulate {emu.scenario.name}", " samples",
                                              enabled=progress) as bar:
        done = 0
        while done < n_total:
            n = min(per_block, n_total - done)
            block, truth = emu.read(n)
            sink.write(block, truth)
            done += n
            bar.update(n)


class _CsvSink:
    """The CSV layout of :func:`simulate` (one row per sample instant)."""

    def __init__(self, path: str | Path, emu: EmulatedArray) -> None:
        self.emu = emu
        self.axes = [AXES.index(a) for a in emu.scenario.axes]
        self.f = open(path, "w", encoding="utf-8", newline="")
        cols = ["t_ns"] + [f"truth_{AXES[i]}" for i in self.axes] + list(emu.channels)
        if emu.units == "z":
            cols += [f"{ch}/S" for ch in emu.channels]
        self.f.write(f"# gyrobench simulate: scenario {emu.scenario.name}, units {emu.units}, "
                     f"S = {emu.nominal_S!r}\n" + ",".join(cols) + "\n")

    def write(self, block, truth) -> None:
        cols = [truth.omega[:, self.axes], block.values]
        if self.emu.units == "z":
            cols.append(block.values / self.emu.S)
        self.f.write(csv_rows(truth.t_ns, np.hstack(cols)))

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.f.close()
