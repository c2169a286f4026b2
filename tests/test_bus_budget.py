"""I2C bus budgets: the load a config puts on each bus, counted bit by bit, and what
an emulated bus does over 100 % (its FIFOs overflow at the rate the budget predicts)."""

import re
from pathlib import Path

import numpy as np
import pytest

from drivers import chips
from drivers.budget import bus_loads
from drivers.config import load_bench, loads
from hil.block import Status
from replay.reader import LogReader
from loghelpers import run_cli

ROOT = Path(__file__).resolve().parents[1]
#: examples/emulated-16.toml as it was before bus budgets: 16 MPU-6050 at 1 kHz, one bus
OVERLOADED = ROOT / "tests" / "data" / "emulated-16-overloaded.toml"

# Hand counts in SCL periods (UM10204): a byte with its ACK is 9, START / repeated
# START / STOP 1 each. A register read of n bytes: S, addr+W, pointer, Sr, addr+R,
# n bytes, P; a mux control write: S, addr+W, control byte, P.


def reg_read(n):
    return 1 + 9 + 9 + 1 + 9 + 9 * n + 1


MUX_WRITE = 1 + 9 + 9 + 1


def test_sixteen_mpu6050_at_1khz_hand_count():
    # MPU-6050 (RM-MPU-6000A-00): FIFO 1024 bytes of 6-byte frames = 170 frames, full
    # in 170 ms at 1 kHz; the driver polls at 40 % of that, 68 ms: 68 frames, 408 bytes
    # a poll, read as 13 bursts of 30 bytes (5 frames in the 32-byte SMBus block) and
    # one of 18. Status: INT_STATUS (0x3A, 1 byte) and FIFO_COUNT (0x72, 2 bytes) apart.
    per_poll = reg_read(1) + reg_read(2) + 13 * reg_read(30) + reg_read(18)
    assert per_poll == 4179
    # one round visits mux0 channels 0..3 then mux1 channels 0..3: 3 channel changes
    # per mux, and twice closing one mux and opening the other: 10 control writes
    per_round = 16 * per_poll + 10 * MUX_WRITE
    hand = per_round * 1000 / 68  # periods per second
    (b,) = bus_loads(load_bench(OVERLOADED))
    assert b.clock_hz == 400_000
    assert b.bits_per_s == pytest.approx(hand, rel=0.02)
    assert b.load == pytest.approx(hand / 400_000, rel=0.02)
    assert b.load > 2.4


def test_two_icm42688_on_a_1mhz_bus_hand_count():
    text = '''
[buses]
fast = { device = "emulated", clock_khz = 1000 }

[defaults]
part = "ICM-42688-P"
odr_hz = 500

[[gyros]]
name = "a"
address = 0x68

[[gyros]]
name = "b"
address = 0x69
'''
    cfg = loads(text, "fast.toml")
    spec = chips.part("ICM-42688-P")
    # DS-000347 §6: gyro-only packets of 8 bytes (header, gyro, temperature) in 2 kB
    assert spec.fifo.frame == 8 and spec.fifo.capacity == 2048
    # 256 frames, full in 512 ms at 500 Hz; 40 % of it is past the 100 ms cap: 10 polls a
    # second of 50 frames = 400 bytes = 12 bursts of 32 (4 frames) and one of 16.
    # INT_STATUS (0x2D) and the count (0x2E, 0x2F) are adjacent: one 3-byte read. No mux.
    per_poll = reg_read(3) + 12 * reg_read(32) + reg_read(16)
    assert per_poll == 4047
    hand = 2 * per_poll * 10
    (b,) = bus_loads(cfg)
    assert b.clock_hz == 1_000_000
    assert b.bits_per_s == pytest.approx(hand, rel=0.02)
    assert b.load == pytest.approx(hand / 1e6, rel=0.02)


def test_a_part_slower_than_the_bus_clock_is_refused(capsys, tmp_path):
    p = tmp_path / "b.toml"
    p.write_text('[buses]\nmain = { device = "emulated", clock_khz = 1000 }\n'
                 '[[gyros]]\nname = "g"\npart = "MPU-6050"\naddress = 0x68\n')
    code, _, err = run_cli(["scan", "--emulate", p], capsys)
    assert code == 2 and "[buses].main.clock_khz: 1000 kHz" in err and "400 kHz" in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("command", ["record", "scan", "init"])
def test_the_old_sixteen_chip_example_is_refused_with_its_load(command, capsys, tmp_path):
    (b,) = bus_loads(load_bench(OVERLOADED))
    args = {"record": ["record", OVERLOADED, "--duration", "1s", "-o", tmp_path / "r.mcap"],
            "scan": ["scan", "--emulate", OVERLOADED],
            "init": ["init", "--emulate", OVERLOADED, "-o", tmp_path / "bench.toml"]}[command]
    code, out, err = run_cli(args, capsys)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    assert "[buses].main" in lines[0] and f"{100 * b.load:.1f} %" in lines[0]
    assert "would fit: 6 of its 16 gyros" in lines[0]
    assert not (tmp_path / "r.mcap").exists() and not (tmp_path / "bench.toml").exists()


def test_examples_fit_and_commands_print_the_load(capsys, tmp_path):
    for name in ("emulated-16.toml", "emulated-mixed.toml", "rpi-4-mpu6050.toml"):
        assert all(b.load < 1.0 for b in bus_loads(load_bench(ROOT / "examples" / name))), name
    code, out, err = run_cli(["scan", "--emulate", ROOT / "examples" / "emulated-16.toml"], capsys)
    assert code == 0, err
    m = re.search(r"bus main: load ([\d.]+) % of 400 kHz", out)
    (b,) = bus_loads(load_bench(ROOT / "examples" / "emulated-16.toml"))
    assert m and float(m.group(1)) == round(100 * b.load, 1)


def test_overloaded_bus_overflows_at_the_predicted_rate(capsys, tmp_path):
    """With --allow-overload the emulated bus takes the time its transactions take:
    the chips' FIFOs overflow, each overflow is an event, and their rate is what
    the budget predicts (the bus carries 1/load of the samples; each overflow
    loses a full FIFO)."""
    out = tmp_path / "over.mcap"
    seconds = 6.0
    code, stdout, err = run_cli(["record", OVERLOADED, "--duration", f"{seconds}s", "-o", out,
                                 "--allow-overload", "--clock", "virtual"], capsys)
    assert code == 0, err
    assert "bus main: load 246" in stdout  # printed, not refused
    (b,) = bus_loads(load_bench(OVERLOADED))
    with LogReader(out) as r:
        events = list(r.events())
        blocks = list(r.blocks("board16"))
    over = [e for e in events if "FIFO overflow" in e.text]
    t0 = 1.0  # past the first fill of the FIFOs (170 ms) and its transient
    per_chip = {}
    for e in over:
        if e.t_ns >= t0 * 1e9:
            per_chip[e.source] = per_chip.get(e.source, 0) + 1
    assert len(per_chip) == 16
    measured = sum(per_chip.values()) / 16 / (seconds - t0)
    predicted = b.fifo_overflows_per_s(b.chips[0])
    assert predicted == pytest.approx(1000 * (1 - 1 / b.load) / 170)
    assert measured == pytest.approx(predicted, rel=0.15), (measured, predicted)
    # and the samples the log has are the share the bus could carry; the rest is MISSING
    st = np.concatenate([x.status for x in blocks])[:, ::3]
    t = np.concatenate([x.t_ns for x in blocks])
    late = st[t >= t0 * 1e9]
    kept = 1 - np.count_nonzero(late & Status.MISSING) / late.size
    assert kept == pytest.approx(1 / b.load, rel=0.1)
