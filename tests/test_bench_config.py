"""Bench configs: every mistake is one exit-2 line naming the key, and nothing is written."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

import cli
from drivers import config as bench_config
from hil.errors import BadInput

ROOT = Path(__file__).resolve().parents[1]

BASE = '''
[bench]
name = "t"

[buses]
main = "emulated"

[[muxes]]
name = "mux0"
address = 0x70

[[gyros]]
name = "a"
part = "MPU-6050"
address = 0x68
mux = "mux0"
channel = 0
range_dps = 250
odr_hz = 1000

[[gyros]]
name = "b"
part = "LSM6DSO"
address = 0x6A
range_dps = 500
odr_hz = 833

[emulation]
seed = 1
'''

A = 'name = "a"\n'
B = 'name = "b"\n'


def sub(old, new, count=1):
    def f(text):
        assert old in text, old
        return text.replace(old, new, count)
    return f


def add(extra):
    return lambda text: text + "\n" + extra


def in_a(line):
    return sub(A, A + line + "\n")


def in_b(line):
    return sub(B, B + line + "\n")


FAULT = '[[faults]]\ndevice = "a"\n'

# (id, edit of BASE, text the one-line message must contain)
CASES = [
    ("unknown part", sub('part = "MPU-6050"', 'part = "MPU-9999"'), "[[gyros]][0].part"),
    ("address out of range", sub("address = 0x68", "address = 0x80"), "[[gyros]][0].address"),
    ("address below range", sub("address = 0x68", "address = 0x01"), "[[gyros]][0].address"),
    ("address the part cannot have", sub("address = 0x68", "address = 0x6B"), "[[gyros]][0].address"),
    ("duplicate address on one mux channel",
     add('[[gyros]]\nname = "c"\npart = "MPU-6050"\naddress = 0x68\nmux = "mux0"\nchannel = 0\n'),
     "[[gyros]][2].address"),
    ("bus chip at an address used behind a mux",
     add('[[gyros]]\nname = "c"\npart = "MPU-6050"\naddress = 0x68\n'), "collides"),
    ("bus chip at a mux address", add('[[gyros]]\nname = "c"\npart = "ICM-42688-P"\naddress = 0x70\n'),
     "[[gyros]][2].address"),
    ("ODR the part does not support", sub("odr_hz = 833", "odr_hz = 1000"), "[[gyros]][1].odr_hz"),
    ("ODR not reachable with the low-pass setting",
     sub("range_dps = 250\nodr_hz = 1000", "range_dps = 250\nodr_hz = 8000\ndlpf = 1"), "[[gyros]][0].odr_hz"),
    ("range not supported", sub("range_dps = 500", "range_dps = 300"), "[[gyros]][1].range_dps"),
    ("mux channel out of 0..7", sub("channel = 0", "channel = 8"), "[[gyros]][0].channel"),
    ("negative mux channel", sub("channel = 0", "channel = -1"), "[[gyros]][0].channel"),
    ("unknown mux", sub('mux = "mux0"', 'mux = "mux9"'), "[[gyros]][0].mux"),
    ("unknown bus", in_a('bus = "other"'), "[[gyros]][0].bus"),
    ("missing address", sub("address = 0x6A\n", ""), "[[gyros]][1].address: missing"),
    ("missing part", sub('part = "LSM6DSO"\n', ""), "[[gyros]][1].part: missing"),
    ("missing mux channel", sub("channel = 0\n", ""), "[[gyros]][0].channel: missing"),
    ("missing gyro name", sub(B, ""), "[[gyros]][1].name: missing"),
    ("missing [buses]", sub('[buses]\nmain = "emulated"\n', ""), "[buses]: missing"),
    ("wrong type: odr", sub("odr_hz = 833", 'odr_hz = "fast"'), "[[gyros]][1].odr_hz"),
    ("wrong type: channel", sub("channel = 0", 'channel = "zero"'), "[[gyros]][0].channel"),
    ("wrong type: address", sub("address = 0x6A", "address = [106]"), "[[gyros]][1].address"),
    ("wrong type: range", sub("range_dps = 500", "range_dps = true"), "[[gyros]][1].range_dps"),
    ("unknown gyro key", in_a('colour = "red"'), "[[gyros]][0].colour"),
    ("unknown mux key", sub("address = 0x70", "address = 0x70\nlanes = 8"), "[[muxes]][0].lanes"),
    ("unknown top-level table", add("[extra]\nx = 1\n"), "extra"),
    ("unknown emulation key", sub("seed = 1", "seed = 1\nspeed = 2"), "[emulation].speed"),
    ("duplicate gyro name", sub(B, A), "[[gyros]][1].name"),
    ("gyro named like a mux", sub(B, 'name = "mux0"\n'), "[[gyros]][1].name"),
    ("invalid gyro name", sub(B, 'name = "b.1"\n'), "[[gyros]][1].name"),
    ("channel without a mux", in_b("channel = 1"), "[[gyros]][1].channel"),
    ("bad dlpf code", in_a("dlpf = 9"), "[[gyros]][0].dlpf"),
    ("unknown mux part", sub("address = 0x70", 'address = 0x70\npart = "PCA9999"'), "[[muxes]][0].part"),
    ("mux address the part cannot have", sub("address = 0x70", "address = 0x50"), "[[muxes]][0].address"),
    ("two muxes at one address", add('[[muxes]]\nname = "mux1"\naddress = 0x70\n'), "[[muxes]][1].address"),
    ("bad bus value", sub('main = "emulated"', 'main = "usb"'), "[buses].main"),
    ("bad bench name", sub('name = "t"', 'name = "my bench"'), "[bench].name"),
    ("bad fault kind", add(FAULT + 'kind = "explode"\nstart = 1.0\n'), "[[faults]][0].kind"),
    ("fault on an unknown device", add('[[faults]]\ndevice = "zz"\nkind = "nack"\nstart = 1\nduration = 1\n'),
     "[[faults]][0].device"),
    ("negative fault duration", add(FAULT + 'kind = "nack"\nstart = 1.0\nduration = -2.0\n'),
     "[[faults]][0].duration"),
    ("nack without duration", add(FAULT + 'kind = "nack"\nstart = 1.0\n'), "[[faults]][0].duration"),
    ("negative fault start", add(FAULT + 'kind = "vanish"\nstart = -1.0\n'), "[[faults]][0].start"),
    ("unknown fault key", add(FAULT + 'kind = "vanish"\nstart = 1.0\nuntil = 3\n'), "[[faults]][0].until"),
    ("spikes with two values", add(FAULT + 'kind = "spikes"\nstart = 1.0\nvalues = [1.0, 2.0]\n'),
     "[[faults]][0].values"),
    ("stuck mux", add('[[faults]]\ndevice = "mux0"\nkind = "stuck"\nstart = 1\nduration = 1\n'),
     "[[faults]][0].kind"),
    ("bad scenario name", sub("seed = 1", 'seed = 1\nscenario = "no-such-scenario"'), "[emulation].scenario"),
    ("unknown error-model key", sub("seed = 1", "seed = 1\nerrors.noise = 1.0"), "[emulation].errors.noise"),
    ("bad stimulus type", sub("seed = 1", 'seed = 1\nstimulus.z = { type = "square" }'),
     "[emulation].stimulus.z.type"),
    ("bad emulation clock", sub("seed = 1", 'seed = 1\nclock = "fast"'), "[emulation].clock"),
    ("negative seed", sub("seed = 1", "seed = -1"), "[emulation].seed"),
    ("TOML syntax error", sub("odr_hz = 833", "odr_hz = = 833"), "TOML syntax error"),
]


def run_cli(args, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(list(args))
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


def test_base_config_is_valid():
    cfg = bench_config.loads(BASE, "base.toml")
    assert [g.name for g in cfg.gyros] == ["a", "b"]
    assert cfg.gyros[0].mux == "mux0" and cfg.gyros[0].channel == 0


def test_there_are_at_least_30_distinct_mistakes():
    assert len({c[0] for c in CASES}) == len(CASES) >= 30


@pytest.mark.parametrize("edit,key", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_config_exits_2_naming_the_key(tmp_path, capsys, edit, key):
    path = tmp_path / "bench.toml"
    path.write_text(edit(BASE))
    out = tmp_path / "run.mcap"
    code, stdout, err = run_cli(["record", str(path), "--duration", "1s", "-o", str(out)], capsys)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert str(path) in lines[0] and key in lines[0], lines[0]
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [path]


def test_bad_config_exit_code_from_the_console_script(tmp_path):
    path = tmp_path / "bench.toml"
    path.write_text(BASE.replace("odr_hz = 833", "odr_hz = 1000"))
    out = tmp_path / "run.mcap"
    r = subprocess.run([sys.executable, "-c", "import cli; cli.main()", "record", str(path), "--duration", "1s",
                        "-o", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2
    assert re.search(r"\[\[gyros\]\]\[1\]\.odr_hz: 1000 Hz is not an ODR of the LSM6DSO", r.stderr), r.stderr
    assert "833" in r.stderr and not out.exists()


def test_defaults_fill_part_range_and_odr():
    text = BASE.replace('[[muxes]]', '[defaults]\nrange_dps = 500\n\n[[muxes]]', 1)
    text = text.replace('part = "MPU-6050"\n', "").replace("range_dps = 250\n", "")
    text = text.replace('[defaults]\n', '[defaults]\npart = "MPU-6050"\n')
    cfg = bench_config.loads(text, "d.toml")
    a, b = cfg.gyros
    assert (a.part, a.range_dps, a.odr_hz) == ("MPU-6050", 500.0, 1000.0)
    assert (b.part, b.range_dps) == ("LSM6DSO", 500.0)
    # without odr_hz: the part's ODR nearest 1 kHz
    c = bench_config.loads(BASE.replace("odr_hz = 833\n", ""), "e.toml").gyros[1]
    assert c.odr_hz == 833.0


def test_hardware_bus_cannot_take_faults_or_virtual_clock(tmp_path, capsys):
    hw = BASE.replace('main = "emulated"', "main = 1")
    with pytest.raises(BadInput, match=r"\[\[faults\]\]\[0\]\.device: 'a' is on a hardware bus"):
        bench_config.loads(hw + FAULT + 'kind = "nack"\nstart = 1\nduration = 1\n', "hw.toml")
    path = tmp_path / "hw.toml"
    path.write_text(hw)
    code, _, err = run_cli(["record", str(path), "--duration", "1s", "-o", str(tmp_path / "r.mcap"),
                            "--clock", "virtual"], capsys)
    assert code == 2 and "--clock virtual" in err and "/dev/i2c-1" in err


def test_missing_linux_bus_is_exit_3_and_writes_nothing(tmp_path, capsys):
    path = tmp_path / "hw.toml"
    path.write_text(BASE.replace('main = "emulated"', "main = 99"))
    out = tmp_path / "r.mcap"
    code, _, err = run_cli(["record", str(path), "--duration", "1s", "-o", str(out)], capsys)
    assert code == 3 and err.count("\n") == 1 and "/dev/i2c-99" in err
    assert not out.exists()


def test_every_example_config_loads():
    names = sorted(p.name for p in (ROOT / "examples").glob("*.toml"))
    for name in ("emulated-16.toml", "emulated-mixed.toml", "rpi-4-mpu6050.toml"):
        assert name in names
        bench_config.load_bench(ROOT / "examples" / name)
    rpi = bench_config.load_bench(ROOT / "examples" / "rpi-4-mpu6050.toml")
    assert rpi.buses["main"].number == 1 and rpi.hardware_buses == ["main"]


# ----------------------------------------------------------------------------- [emulation] merge rule

MERGE = '''
[emulation]
scenario = "static"
seed = 2

[emulation.errors]
arw = 1e-4

[emulation.stimulus]
z = { type = "sine", amplitude = 0.1, frequency = 2.0 }
'''


@pytest.mark.parametrize("devices", ["i2c", "serial"])
def test_emulation_tables_override_the_scenario_key_by_key(devices, tmp_path):
    """One rule for every emulated device: an inline key replaces the scenario's, the
    scenario's other keys stay (static: bias instability, RRW, spreads); a stimulus
    axis is replaced whole."""
    from hil.scenario import load_scenario

    if devices == "i2c":
        text = BASE.replace("[emulation]\nseed = 1\n", "") + MERGE
    else:
        text = ('[[serial]]\nname = "s"\nport = "x"\nchannels = 2\nrate = 100\nscale = 1\n'
                'units = "rad/s"\n' + MERGE)
    cfg = bench_config.loads(text, str(tmp_path / "m.toml"), tmp_path)
    emu = cfg.emulation
    sc = emu.scenario if devices == "i2c" else emu.scenario_for(cfg.serial[0])
    static = load_scenario("static").errors
    assert sc.errors.arw == 1e-4
    assert sc.errors.bias_instability == static.bias_instability == pytest.approx(2.4241e-05)
    assert sc.errors.rrw == static.rrw and sc.errors.scale_spread == static.scale_spread
    assert sc.errors.bi_tau == static.bi_tau
    assert emu.tables["stimulus"]["z"] == {"type": "sine", "amplitude": 0.1, "frequency": 2.0}
    assert emu.seed == 2


def test_merge_tables_rule():
    from hil.bench import merge_tables

    base = {"errors": {"arw": 1, "rrw": 2}, "stimulus": {"z": {"type": "steps", "times": [1]}, "x": 0.0}}
    over = {"errors": {"arw": 5}, "stimulus": {"z": {"type": "constant", "value": 1.0}}}
    assert merge_tables(base, over) == {"errors": {"arw": 5, "rrw": 2},
                                        "stimulus": {"z": {"type": "constant", "value": 1.0}, "x": 0.0}}
