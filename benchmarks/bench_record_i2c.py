"""Recording 64 emulated MPU-6050s at 1 kHz through the real recorder, on the virtual clock.

The whole `hil record` path: a bench config (4 TCA9548As x 8 channels x 2
addresses), chips fed by the truth model + error model (one
``hil.emulator.EmulatedArray`` for the 64 chips), every bus access through the
smbus2-style methods of ``EmulatedBus``, the I2C recorder source, and the MCAP
writer.  Prints virtual seconds recorded per wall second (target >= 5x).

Without manufacturing spread every chip has the same truth-model coefficients,
so the truth model integrates one channel per axis (3 for the whole bench) and
the cost is the bus emulation, the drivers and the log.  ``--spread`` gives
each of the 192 channels its own coefficients (192 truth channels), which is
what a spread-on bench costs.

    python benchmarks/bench_record_i2c.py [SECONDS] [--spread]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers import config as bench_config  # noqa: E402
from drivers.bench import i2c_sources  # noqa: E402
from hil.recorder import VirtualClock, record  # noqa: E402


def bench_text(n_chips: int = 64, odr: float = 1000.0, spread: bool = False) -> str:
    # 6 chips at 1 kHz load a 400 kHz bus to 93 % (drivers.budget): one bus, one mux each
    per_bus = 6
    buses = (n_chips + per_bus - 1) // per_bus
    lines = ['[bench]\nname = "bench64"\n',
             "[buses]\n" + "".join(f'b{k} = "emulated"\n' for k in range(buses)),
             f'[defaults]\npart = "MPU-6050"\nrange_dps = 500\nodr_hz = {odr}\n']
    for k in range(buses):
        lines.append(f'[[muxes]]\nname = "mux{k}"\nbus = "b{k}"\naddress = 0x70\n')
    for i in range(n_chips):
        k, j = divmod(i, per_bus)
        lines.append(f'[[gyros]]\nname = "g{i:02d}"\nbus = "b{k}"\nmux = "mux{k}"\nchannel = {j // 2}\n'
                     f'address = 0x{(0x68, 0x69)[j % 2]:02x}\n')
    lines.append('[emulation]\nseed = 3\nclock = "virtual"\n'
                 'stimulus.z = { type = "sine", amplitude = 0.5, frequency = 2.0 }\n'
                 'errors.arw = 8.7266e-05\nerrors.bias_spread = 8.7266e-04\n')
    if spread:
        lines.append("spread.a0 = 1e-3\nspread.b0 = 1e-3\n")
    return "\n".join(lines)


def main(seconds: float = 20.0, spread: bool = False) -> float:
    text = bench_text(spread=spread)
    cfg = bench_config.loads(text, "bench64.toml")
    t_setup = time.perf_counter()
    sources = i2c_sources(cfg, clock="virtual", duration_s=seconds)
    setup = time.perf_counter() - t_setup
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench64.mcap"
        t0 = time.perf_counter()
        res = record(sources, out, seconds, clock=VirtualClock(), config_text=text, progress=False)
        wall = time.perf_counter() - t0
        size = out.stat().st_size
    rows = sum(res.samples.values())
    channels = sum(res.channels.values())
    missing = sum(s.stats()["missing"] for s in sources)
    hub = sources[0]._truth
    truth_channels = sum(g.emu.model.channels for g in hub.groups.values())
    print(f"64 x MPU-6050 @ 1 kHz, hil record path, virtual clock, manufacturing spread "
          f"{'ON' if spread else 'OFF'} ({truth_channels} truth-model channels for 192 gyro axes): "
          f"{res.duration_s:.1f} s recorded in {wall:.2f} s wall = {res.duration_s / wall:.1f}x real time "
          f"({rows} rows x {channels} channels over {len(sources)} buses, {missing} missing, "
          f"MCAP {size / 1e6:.1f} MB; bring-up {setup:.2f} s wall not counted)")
    return res.duration_s / wall


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    main(float(args[0]) if args else 20.0, spread="--spread" in sys.argv)
