"""The example board's tests: a driver against register-level emulated chips, a fusion
against the truth, the board against its spec. Fixtures and the gyro_spec marker
come from gyrobench's pytest plugin; no conftest is needed.

`test_average_meets_the_tight_spec` fails on purpose, to show how a broken
limit is reported: deselect it with `-k "not tight"`.
"""

import errno
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from mydriver import Mpu6050
from myfusion import median_rate

HERE = Path(__file__).resolve().parents[1]
BENCH = HERE / "bench.toml"
# The same bench as a dict, without its NACK fault: a clean record for the spec.
CLEAN = {k: v for k, v in tomllib.loads(BENCH.read_text()).items() if k != "faults"}


def test_driver_identifies_every_chip_behind_the_mux(emulated_bench):
    bus = emulated_bench(BENCH)
    for channel in (0, 1):
        for address in (0x68, 0x69):
            assert Mpu6050(bus, address, mux_channel=channel).who_am_i() == 0x68
    with pytest.raises(OSError) as e:  # nothing at 0x6A: a NACK, as a Linux adapter reports it
        Mpu6050(bus, 0x6A, mux_channel=0).who_am_i()
    assert e.value.errno == errno.ENXIO


def test_driver_reads_a_static_rate_near_zero(emulated_bench):
    bus = emulated_bench(CLEAN)
    gyro = Mpu6050(bus, 0x68, mux_channel=0)
    gyro.start()
    bus.clock.advance(100_000_000)  # let the chip sample for 0.1 s of bus time
    rates = [gyro.rate() for _ in range(20)]
    # Ω = 0: what is read is bias and noise, well inside 1 °/s
    assert all(abs(w) < math.radians(1.0) for r in rates for w in r)


def test_driver_sees_the_configured_nack(emulated_bench):
    bus = emulated_bench(BENCH)
    gyro = Mpu6050(bus, 0x69, mux_channel=1)  # g03: NACKs from t = 2 s for 0.5 s
    gyro.start()
    bus.clock.advance(2_100_000_000 - bus.clock.now_ns())
    with pytest.raises(OSError):
        gyro.rate()
    bus.clock.advance(600_000_000)
    gyro.start()  # after the window the chip answers again
    assert len(gyro.rate()) == 3


def test_median_fusion_tracks_the_truth(recorded_log):
    from replay.align import aligned
    from replay.reader import LogReader

    log = recorded_log(CLEAN, "20s", seed=11)
    with LogReader(log) as r:
        rows = list(aligned(r, "board4"))  # (samples, truth at their instants, -)
    z = [i for i, c in enumerate(rows[0][0].channels) if c.endswith(".z")]
    values = np.concatenate([b.values[:, z] for b, _, _ in rows])
    omega = np.concatenate([t[:, 2] for _, t, _ in rows])
    ok = np.isfinite(omega)
    err_one = values[ok, 0] - omega[ok]
    err_fused = median_rate(values[ok]) - omega[ok]
    # 4 gyros with independent noise: the median's error is well below one gyro's
    assert np.mean(err_fused**2) < 0.6 * np.mean(err_one**2)


@pytest.mark.gyro_spec("../specs/board.toml")
def test_board_meets_its_spec(recorded_log, gyro_report):
    report = gyro_report(recorded_log(CLEAN, "30s"))
    report.assert_spec()
    n_avg = report.assert_within("average", "N_deg_per_sqrt_h", axis="z", max=0.25)
    assert n_avg < report.coefficient("g00.z", "N_deg_per_sqrt_h")


@pytest.mark.gyro_spec("../specs/tight.toml")
def test_average_meets_the_tight_spec(recorded_log, gyro_report):
    gyro_report(recorded_log(CLEAN, "30s")).assert_spec()  # fails on purpose
