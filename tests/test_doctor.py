"""``hil doctor`` on fake trees: each problem found, and the documented advice for it."""

from __future__ import annotations

import grp
import json
import os
import re
from pathlib import Path
from types import SimpleNamespace

import pytest

from drivers import doctor
from drivers.doctor import ADVICE, Roots
from drivers.emulated import EmulatedBus
from drivers.emulated_iio import EmulatedIIODevice
from loghelpers import run_cli

ROOT = Path(__file__).resolve().parents[1]
USER = 1000  # an ordinary user, in no group owning the fake files (they are root's)


def tree(tmp_path, *, i2c=(), modules=""):
    for n in i2c:
        p = tmp_path / "dev" / f"i2c-{n}"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("")
        os.chmod(p, 0o660)
    (tmp_path / "dev").mkdir(parents=True, exist_ok=True)
    (tmp_path / "proc").mkdir(exist_ok=True)
    (tmp_path / "proc" / "modules").write_text(modules)
    (tmp_path / "sys").mkdir(exist_ok=True)
    return Roots.under(tmp_path)


def only(findings, status):
    assert len(findings) == 1, findings
    assert findings[0].status == status, findings[0]
    return findings[0]


def test_no_i2c_dev(tmp_path):
    f = only(doctor.check_i2c_dev(tree(tmp_path, modules="snd_pcm 1 0 - Live 0x0\n")), "problem")
    assert f.kind == "no_i2c_dev" and f.advice == ADVICE["no_i2c_dev"]
    assert "modprobe i2c-dev" in f.advice and "dtparam=i2c_arm=on" in f.advice


def test_i2c_dev_loaded_but_no_bus(tmp_path):
    f = only(doctor.check_i2c_dev(tree(tmp_path, modules="i2c_dev 20480 0 - Live 0x0\n")), "problem")
    assert f.kind == "no_i2c_bus"


def test_i2c_buses_found(tmp_path):
    f = only(doctor.check_i2c_dev(tree(tmp_path, i2c=(10, 1))), "ok")
    assert f.detail.index("i2c-1") < f.detail.index("i2c-10")


def test_no_permission_on_i2c(tmp_path):
    roots = tree(tmp_path, i2c=(1,))
    gid = os.stat(tmp_path / "dev" / "i2c-1").st_gid
    try:
        group = grp.getgrgid(gid).gr_name
    except KeyError:  # a gid with no name is shown as its number
        group = str(gid)
    f = only(doctor.check_i2c_access(roots, uid=USER, groups=[USER]), "problem")
    assert f.kind == "i2c_permission"
    assert f.advice == ADVICE["i2c_permission"].format(group=group)
    assert f"usermod -aG {group} $USER" in f.advice
    # in the device's group: allowed; a world-writable node too
    only(doctor.check_i2c_access(roots, uid=USER, groups=[USER, gid]), "ok")
    os.chmod(tmp_path / "dev" / "i2c-1", 0o666)
    only(doctor.check_i2c_access(roots, uid=USER, groups=[USER]), "ok")
    os.chmod(tmp_path / "dev" / "i2c-1", 0o640)  # group may read only: not enough
    assert doctor.check_i2c_access(roots, uid=USER, groups=[gid])[0].status == "problem"


def test_scan_results():
    bus = EmulatedBus.from_toml(ROOT / "examples" / "emulated-16.toml", model=False)
    f = only(doctor.check_i2c_scan({"main": bus}), "ok")
    assert "16 gyro(s) (MPU-6050)" in f.detail and "2 mux(es)" in f.detail
    f = only(doctor.check_i2c_scan({"1": EmulatedBus([], [])}), "problem")
    assert f.kind == "i2c_nothing" and "pull-ups" in f.advice and f.detail == "bus 1: nothing answers"

    class Hung:
        def read_byte(self, addr, force=None):
            raise OSError(110, "Connection timed out")
        read_byte_data = write_byte = read_i2c_block_data = read_byte

    f = only(doctor.check_i2c_scan({"1": Hung()}), "problem")
    assert f.kind in ("i2c_scan_failed", "i2c_nothing")


def port(device, description="USB Serial"):
    return SimpleNamespace(device=device, description=description)


def test_no_serial_ports(tmp_path):
    f = only(doctor.check_serial_ports([], tree(tmp_path)), "note")
    assert f.kind == "no_serial" and f.advice == ADVICE["no_serial"]


def test_usb_serial_latency_timer(tmp_path):
    roots = tree(tmp_path)
    lat = tmp_path / "sys" / "bus" / "usb-serial" / "devices" / "ttyUSB0" / "latency_timer"
    lat.parent.mkdir(parents=True)
    lat.write_text("16\n")
    dev = str(tmp_path / "dev" / "ttyUSB0")
    f = only(doctor.check_serial_ports([port(dev)], roots), "note")
    assert f.kind == "latency" and "latency_timer 16 ms" in f.detail
    assert f.advice == ADVICE["latency"].format(value=16, path=lat)
    assert f"echo 1 | sudo tee {lat}" in f.advice
    lat.write_text("1\n")
    only(doctor.check_serial_ports([port(dev)], roots), "ok")


def test_serial_port_without_permission(tmp_path):
    roots = tree(tmp_path)
    dev = tmp_path / "dev" / "ttyACM0"
    dev.write_text("")
    os.chmod(dev, 0o660)
    f = only(doctor.check_serial_ports([port(str(dev))], roots, uid=USER, groups=[USER]), "problem")
    assert f.kind == "serial_permission"


def test_pty():
    only(doctor.check_pty(), "ok")

    def broken():
        raise OSError(2, "No such file or directory")

    f = only(doctor.check_pty(broken), "problem")
    assert f.kind == "no_pty" and "devpts" in f.advice


def test_read_only_numba_cache(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "__pycache__").mkdir(parents=True)
    home = tmp_path / "home"
    home.mkdir()
    os.chmod(pkg / "__pycache__", 0o555)
    os.chmod(pkg, 0o555)
    try:
        os.chmod(home, 0o555)
        f = only(doctor.check_numba_cache([pkg], env={}, home=str(home), uid=USER, groups=[USER]), "problem")
        assert f.kind == "numba_cache" and f.advice == ADVICE["numba_cache"]
        assert "NUMBA_CACHE_DIR" in f.advice
        os.chmod(home, 0o777)  # the user-wide cache numba falls back to
        f = only(doctor.check_numba_cache([pkg], env={}, home=str(home), uid=USER, groups=[USER]), "note")
        assert f.kind == "numba_fallback" and str(home / ".cache" / "numba") in f.advice
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o555)
        f = only(doctor.check_numba_cache([pkg], env={"NUMBA_CACHE_DIR": str(ro / "c")}, uid=USER,
                                          groups=[USER]), "problem")
        assert f.kind == "numba_cache" and str(ro / "c") in f.detail
        os.chmod(pkg / "__pycache__", 0o777)
        only(doctor.check_numba_cache([pkg], env={}, home=str(home), uid=USER, groups=[USER]), "ok")
    finally:
        for p in (pkg / "__pycache__", pkg, home):
            os.chmod(p, 0o755)


def test_package_versions():
    have = {"numpy": "2.1.0", "numba": "0.57.1", "click": "8.1.7"}
    out = doctor.check_packages(["numpy>=1.24", "numba>=0.58", "click>=8.1", "smbus2>=0.4",
                                 "tomli>=2.0; python_version < '3.11'"], have.get)
    assert [(f.status, f.kind) for f in out] == [("ok", ""), ("problem", "package_old"),
                                                 ("problem", "package_missing")]
    assert out[0].detail == "numpy 2.1.0, click 8.1.7"
    assert "pip install -U 'numba>=0.58'" in out[1].advice and "0.57.1" in out[1].detail


def test_iio_device_listed(tmp_path):
    dev = EmulatedIIODevice("lsm6dso_gyro", root=tmp_path)
    f = only(doctor.check_iio(str(dev.sysfs), str(dev.dev_root)), "ok")
    assert "iio:device0 (lsm6dso_gyro): gyro xyz, buffered" == f.detail
    os.chmod(dev.node, 0o600)
    f = only(doctor.check_iio(str(dev.sysfs), str(dev.dev_root), uid=USER, groups=[USER]), "problem")
    assert f.kind == "iio_permission"


def test_cli_exit_codes_and_json(tmp_path, capsys):
    bare = tmp_path / "bare"
    tree(bare)
    code, out, err = run_cli(["doctor", "--root", bare, "--no-scan", "--json"], capsys)
    assert code == 1 and err.strip() == "hil: error: 1 problem(s) found: i2c-dev"
    data = json.loads(out)
    assert data["version"] == 1 and data["ok"] is False
    kinds = {c["kind"] for c in data["checks"] if c["status"] != "ok"}
    assert kinds == {"no_i2c_dev", "no_serial"}
    board = tmp_path / "board"
    tree(board, i2c=(1,))
    os.chmod(board / "dev" / "i2c-1", 0o666)
    code, out, err = run_cli(["doctor", "--root", board, "--no-scan"], capsys)
    assert code == 0, err
    assert re.search(r"^ok +i2c-dev: 1 I2C bus", out, re.M)
    assert "-> " + ADVICE["no_serial"] in out


def test_every_advice_is_documented():
    text = (ROOT / "docs" / "hardware.md").read_text()
    for kind in ADVICE:
        assert f"`{kind}`" in text, kind
