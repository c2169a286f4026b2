"""`hil scan` / `hil init` on emulated benches: every chip found, with part and mux channel."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from drivers.emulated import EmulatedBus, EmulatedGyro, EmulatedMux
from drivers.i2c import scan
from hil.config import tomllib
from replay.reader import LogReader
from loghelpers import run_cli

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = [ROOT / "examples" / "emulated-16.toml", ROOT / "examples" / "emulated-mixed.toml"]


def wired(path):
    """(address, mux address, channel, part) of every gyro, read from the TOML as written."""
    data = tomllib.loads(path.read_text())
    mux = {m["name"]: m["address"] for m in data.get("muxes", [])}
    part = data.get("defaults", {}).get("part")
    return sorted((g["address"], mux.get(g.get("mux")), g.get("channel"), g.get("part", part))
                  for g in data["gyros"]), sorted(mux.values())


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_scan_finds_every_chip_of_the_examples(path, capsys):
    code, out, err = run_cli(["scan", "--emulate", path, "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert doc["version"] == 1 and len(doc["buses"]) == len(tomllib.loads(path.read_text())["buses"])
    found = sorted((int(d["address"], 16), None if d["mux"] is None else int(d["mux"], 16), d["channel"], d["part"])
                   for bus in doc["buses"] for d in bus["devices"])
    gyros, muxes = wired(path)
    assert found == gyros
    assert sorted(int(m["address"], 16) for bus in doc["buses"] for m in bus["muxes"]) == muxes
    assert all(m["part"] == "TCA9548A" and m["channels"] == 8 for bus in doc["buses"] for m in bus["muxes"])
    assert set(doc["load"]) == {b["bus"] for b in doc["buses"]} and all(0 < v < 1 for v in doc["load"].values())


def test_scan_text_output(capsys):
    code, out, _ = run_cli(["scan", "--emulate", EXAMPLES[1]], capsys)
    assert code == 0
    assert "bus main: 1 mux(es), 4 gyro(s)" in out and "bus aux: 0 mux(es), 1 gyro(s)" in out
    assert re.search(r"bus main: load \d+\.\d % of 400 kHz", out) and "bus aux: load" in out
    assert "0x68   0x70/1  BMI088-gyro  who-am-i 0x0f" in out
    assert "0x6b     bus   L3GD20H  who-am-i 0xd7" in out


def test_scan_reports_unknown_devices_and_leaves_muxes_closed():
    # a chip that answers but has no known who-am-i, behind channel 5
    odd = EmulatedGyro("MPU-6050", 0x69, mux=(0x74, 5), name="odd")
    odd.regs[0x75] = 0x70  # an MPU-6500-like id: not a supported part
    mux = EmulatedMux(0x74)
    bus = EmulatedBus([EmulatedGyro("LSM6DSO", 0x6B, name="lsm"), odd], [mux])
    res = scan(bus, "t")
    assert [(a, s.part) for a, s in res.muxes] == [(0x74, "TCA9548A")]
    got = [(d.address, d.mux, d.channel, d.part) for d in res.devices]
    assert got == [(0x6B, None, None, "LSM6DSO"), (0x69, 0x74, 5, None)]
    assert mux.control == 0


def test_scan_of_a_missing_bus_is_exit_3(capsys):
    code, out, err = run_cli(["scan", "--bus", "97"], capsys)
    assert code == 3 and "/dev/i2c-97" in err and err.count("\n") == 1


def test_scan_needs_exactly_one_of_bus_or_emulate(capsys):
    code, _, err = run_cli(["scan"], capsys)
    assert code == 2 and "--bus" in err


def test_init_then_record(tmp_path, capsys):
    cfg = tmp_path / "bench.toml"
    code, out, err = run_cli(["init", "--emulate", EXAMPLES[0], "-o", cfg], capsys)
    assert code == 0, err
    assert "16 gyro(s), 2 mux(es)" in out
    gyros, muxes = wired(cfg)
    assert gyros == wired(EXAMPLES[0])[0] and muxes == [0x70, 0x71]
    # a second init does not overwrite without --force
    code, _, err = run_cli(["init", "--emulate", EXAMPLES[0], "-o", cfg], capsys)
    assert code == 2 and "--force" in err
    run = tmp_path / "run.mcap"
    code, out, err = run_cli(["record", cfg, "--duration", "2s", "-o", run], capsys)
    assert code == 0, err
    with LogReader(run) as r:
        blocks = list(r.blocks("board16"))
        devices = r.devices()
    n = sum(b.n for b in blocks)
    # init picks the fastest ODR that leaves the bus at most 80 % loaded: 250 Hz for 16 MPU-6050
    assert "odr_hz = 250.0" in cfg.read_text() and "odr_hz = 1000" not in cfg.read_text()
    assert n == 500 and all(len(b.channels) == 48 for b in blocks)
    assert not any(np.isnan(b.values).any() for b in blocks)
    assert sorted(d["part"] for d in devices) == ["MPU-6050"] * 16
