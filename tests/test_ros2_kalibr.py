"""Kalibr accepts the imu.yaml files of ``hil report``: read back with a
reimplementation of Kalibr's own checks, values against the noise put in.

Kalibr (github.com/ethz-asl/kalibr, aslam_offline_calibration/kalibr/python/
kalibr_common/ConfigReader.py) loads the file with ``yaml.safe_load``; its
``ImuParameters`` getters raise "Field … missing" on a KeyError and "invalid …"
when a density, random walk or update_rate is ≤ 0, and require ``rostopic`` to be
a string. :class:`KalibrImuParameters` below does the same, and gives the
discrete-time noise as Kalibr computes it (``σ / sqrt(1 / update_rate)``).
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import Reader

ROOT = Path(__file__).resolve().parents[1]
RATE = 10.0
ACCEL = ["--accel-noise-density", "0.006", "--accel-random-walk", "0.0002"]


class KalibrError(RuntimeError):
    pass


class KalibrImuParameters:
    """The checks of Kalibr's ImuParameters (ConfigReader.py), rewritten for the test."""

    def __init__(self, path):
        with open(path) as f:
            self.data = yaml.safe_load(f)

    def _get(self, key):
        try:
            return self.data[key]
        except KeyError:
            raise KalibrError(f"[ImuConfig Reader]: Field '{key}' missing in file") from None

    def get_ros_topic(self):
        topic = self._get("rostopic")
        if not isinstance(topic, str):
            raise KalibrError("rostopic has to be a string")
        return topic

    def get_update_rate(self):
        rate = self._get("update_rate")
        if rate <= 0.0:
            raise KalibrError("invalid update_rate")
        return rate

    def _stats(self, kind):
        nd, rw = self._get(f"{kind}_noise_density"), self._get(f"{kind}_random_walk")
        if nd <= 0.0:
            raise KalibrError(f"invalid {kind}_noise_density")
        if rw <= 0.0:
            raise KalibrError(f"invalid {kind}_random_walk")
        return nd / math.sqrt(1.0 / self.get_update_rate()), rw, nd

    def get_accelerometer_statistics(self):
        return self._stats("accelerometer")

    def get_gyro_statistics(self):
        return self._stats("gyroscope")

    def load_all(self):
        """What kalibr_calibrate_imu_camera reads of an IMU (printDetails and the topic)."""
        return (self.get_ros_topic(), self.get_update_rate(), self.get_accelerometer_statistics(),
                self.get_gyro_statistics())


def hil(*args):
    r = subprocess.run([sys.executable, "-c", "import cli; cli.main()", *map(str, args)], capture_output=True,
                       text=True, timeout=600)
    return r


def write_csv(path, n_true, k_true, seconds, seed, devices=("g00", "g01"), axes=("x", "z")):
    """White rate noise of density N and a rate random walk of density K (IEEE 952):
    per sample σ = N·√rate and random-walk steps of K/√rate."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    names = [f"{d}.{a}" for d in devices for a in axes]
    cols = n_true * math.sqrt(RATE) * rng.standard_normal((n, len(names)))
    cols += np.cumsum(k_true / math.sqrt(RATE) * rng.standard_normal((n, len(names))), axis=0)
    with open(path, "w") as f:
        f.write("# units: rad/s\n# array: imu\n" + ",".join(names) + "\n")
        np.savetxt(f, cols, delimiter=",", fmt="%.17g")
    return names


def test_kalibr_check_rejects_what_kalibr_rejects(tmp_path):
    """The reimplementation fails where Kalibr fails (else the tests below prove nothing)."""
    good = {"accelerometer_noise_density": 0.006, "accelerometer_random_walk": 0.0002,
            "gyroscope_noise_density": 4e-4, "gyroscope_random_walk": 4e-6, "rostopic": "/imu0",
            "update_rate": 200.0}
    p = tmp_path / "imu.yaml"
    p.write_text(yaml.safe_dump(good))
    KalibrImuParameters(p).load_all()
    for key in good:
        bad = dict(good)
        del bad[key]
        p.write_text(yaml.safe_dump(bad))
        with pytest.raises(KalibrError, match=f"'{key}' missing"):
            KalibrImuParameters(p).load_all()
        if key != "rostopic":
            p.write_text(yaml.safe_dump({**good, key: 0.0}))
            with pytest.raises(KalibrError, match=f"invalid {key}"):
                KalibrImuParameters(p).load_all()


@pytest.fixture(scope="module")
def long_run(tmp_path_factory):
    """1 h at 10 Hz: N and K both on the curve (the +½ slope rises from τ ≈ √3·N/K ≈ 17 s)."""
    d = tmp_path_factory.mktemp("kalibr")
    write_csv(d / "data.csv", 1e-3, 1e-4, 3600, seed=5)
    assert hil("import", d / "data.csv", "--rate", RATE, "-o", d / "run.mcap").returncode == 0
    r = hil("report", d / "run.mcap", "-o", d / "rep", *ACCEL)
    assert r.returncode == 0, r.stderr
    return d, r


def test_report_writes_yaml_kalibr_accepts_per_device_and_average(long_run):
    d, r = long_run
    files = sorted(p.name for p in (d / "rep").glob("imu*.yaml"))
    assert files == ["imu.yaml", "imu_g00.yaml", "imu_g01.yaml"]
    # the topics are those of the ros2-imu export of the same log (read by rosbags)
    assert hil("export", d / "run.mcap", "--format", "ros2-imu", "--average", "-o", d / "bag").returncode == 0
    with Reader(d / "bag") as bag:
        topics = {c.topic for c in bag.connections}
    for name in files:
        topic, rate, (a_d, a_rw, a_nd), (g_d, g_rw, g_nd) = KalibrImuParameters(d / "rep" / name).load_all()
        assert topic in topics, (topic, topics)
        assert rate == RATE and a_nd == 0.006 and a_rw == 0.0002
        assert g_d == pytest.approx(g_nd * math.sqrt(RATE))
        share = 1 / math.sqrt(2) if name == "imu.yaml" else 1.0     # the average of two devices
        assert g_nd == pytest.approx(1e-3 * share, rel=0.10), name   # continuous-time density, rad/s/√Hz
        assert g_rw == pytest.approx(1e-4 * share, rel=0.30), name   # rad/s²/√Hz
        assert "K, identified" in (d / "rep" / name).read_text()
    assert "gyroscope_random_walk" not in r.stderr                   # nothing bounded: nothing to say


def test_k_not_identified_is_bounded_said_and_named(tmp_path):
    """A record too short for K: the file holds the curve's upper bound (above the true K),
    stderr and the HTML say so and name the record length."""
    k_true = 2e-6
    write_csv(tmp_path / "data.csv", 1e-3, k_true, 600, seed=6, devices=("g00",), axes=("z",))
    assert hil("import", tmp_path / "data.csv", "--rate", RATE, "-o", tmp_path / "run.mcap").returncode == 0
    r = hil("report", tmp_path / "run.mcap", "-o", tmp_path / "rep", *ACCEL)
    assert r.returncode == 0, r.stderr
    *_, (g_d, g_rw, g_nd) = KalibrImuParameters(tmp_path / "rep" / "imu.yaml").load_all()
    assert g_nd == pytest.approx(1e-3 / 1, rel=0.10)
    assert g_rw > k_true
    text = (tmp_path / "rep" / "imu.yaml").read_text()
    assert "upper bound" in text.split("gyroscope_random_walk:")[1].splitlines()[0]
    line = next(ln for ln in r.stderr.splitlines() if "average" in ln and "not identified" in ln)
    assert f"{g_rw:.3e}" in line and "record of at least" in line
    need = line.split("record of at least ")[1].split()
    need_s = float(need[0]) * (3600 if need[1] == "h" else 1)
    assert need_s > 600                                      # longer than the record that did not show it
    html = (tmp_path / "rep" / "report.html").read_text()
    assert "Kalibr imu.yaml" in html and "not identified" in html


def test_no_accelerometer_no_file_and_why(tmp_path):
    write_csv(tmp_path / "data.csv", 1e-3, 1e-4, 300, seed=7, devices=("g00",), axes=("z",))
    assert hil("import", tmp_path / "data.csv", "--rate", RATE, "-o", tmp_path / "run.mcap").returncode == 0
    r = hil("report", tmp_path / "run.mcap", "-o", tmp_path / "rep")
    assert r.returncode == 0, r.stderr
    assert not list((tmp_path / "rep").glob("imu*.yaml"))
    assert "imu.yaml not written" in r.stderr and "--accel-noise-density" in r.stderr
    r = hil("report", tmp_path / "run.mcap", "-o", tmp_path / "rep2", "--accel-noise-density", "-1",
            "--accel-random-walk", "1e-4")
    assert r.returncode == 2 and "--accel-noise-density" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_demo_writes_an_imu_yaml_kalibr_accepts(demo_run):
    out, r, _ = demo_run
    assert r.returncode == 0, r.stderr
    topic, rate, accel, (_, g_rw, g_nd) = KalibrImuParameters(out / "report" / "imu.yaml").load_all()
    assert topic == "/imu/static/average" and rate == 100.0
    # the static scenario: ARW 8.7266e-05 rad/√s per gyro, 16 gyros averaged
    assert g_nd == pytest.approx(8.7266e-05 / 4, rel=0.10)
    assert g_rw >= 8.0802e-07 / 4                        # a bound (300 s do not show K) above the true K
    assert len(list((out / "report").glob("imu_*.yaml"))) == 16
