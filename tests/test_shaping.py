"""Output shaping of the emulated parts (hil.shaping, drivers.emulated shaping=True)
against an independent scipy.signal implementation of the same chain:
Butterworth low-pass at the rate the part's filter runs at (scipy.signal.butter,
sosfilt from its steady state), every d-th sample kept, rounded to the LSB."""

import math

import numpy as np
import pytest
from scipy.signal import butter, sosfilt, sosfilt_zi

from drivers import chips
from drivers.emulated import EmulatedBus, EmulatedGyro, FunctionSource, VirtualClock
from hil.shaping import Shaper, Shaping

DEG = math.pi / 180.0


def scipy_chain(x, order, bw, rate, d):
    """The reference: scipy's Butterworth design and sosfilt, started in the steady
    state of the first sample, decimated by d (no anti-aliasing, as the parts do)."""
    sos = butter(order, bw, fs=rate, output="sos")
    zi = sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]
    y, _ = sosfilt(sos, x, axis=0, zi=zi)
    return y[::d]


def test_shaper_equals_scipy_and_does_not_depend_on_blocks():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((5000, 3)) + 0.3
    sh = Shaping(rate_hz=1000.0, bandwidth_hz=42.0, order=2, decimation=10)
    ref = scipy_chain(x, 2, 42.0, 1000.0, 10)
    whole = Shaper(sh, 3).process(x)
    np.testing.assert_allclose(whole, ref, rtol=0, atol=1e-12)
    s = Shaper(sh, 3)
    parts = np.vstack([s.process(x[a:b]) for a, b in ((0, 7), (7, 1234), (1234, 1235), (1235, 5000))])
    np.testing.assert_array_equal(parts, whole)


# (part, ODR, low-pass code, range): the reset (or driver-default) code and one other
SETTINGS = [
    (chips.MPU6050, 100.0, 3, 250), (chips.MPU6050, 100.0, 5, 250),
    (chips.ICM42688P, 200.0, None, 250), (chips.ICM42688P, 200.0, 5, 250),
    (chips.LSM6DSO, 104.0, None, 250), (chips.LSM6DSO, 52.0, 2, 250),
    (chips.BMI088_GYRO, 100.0, 0x05, 250), (chips.BMI088_GYRO, 100.0, 0x07, 250),
    (chips.L3GD20H, 100.0, None, 245), (chips.L3GD20H, 100.0, 1, 245),
]


def read_data_registers(spec, odr, code, rng_dps, src, n):
    """Configure one emulated part (shaping on) as the driver does and read its data
    registers once per output sample on a virtual clock: counts int16[n, 3]."""
    clock = VirtualClock()
    dev = EmulatedGyro(spec, source=src, shaping=True, chunk=4 * n)
    bus = EmulatedBus([dev], clock=clock)
    addr = spec.addresses[0]
    for w in spec.power_on:
        bus.write_byte_data(addr, w.reg, w.value)
    for reg, val in spec.encode(rng_dps, odr, code).items():
        bus.write_byte_data(addr, reg, val)
    t0 = dev._t0
    dt = ">i2" if spec.byteorder == ">" else "<i2"
    out = np.empty((n, 3), np.int16)
    for k in range(n):
        clock.sleep_until(t0 + math.floor(k * 1e9 / odr) + 1)
        raw = bus.read_i2c_block_data(addr, spec.gyro_reg | spec.autoinc_bit, 6)
        out[k] = np.frombuffer(bytes(raw), dtype=dt)
    return t0, out


@pytest.mark.parametrize("spec,odr,code,rng_dps", SETTINGS,
                         ids=[f"{s.part}-{o:g}-{c}" for s, o, c, _ in SETTINGS])
def test_emulated_part_output_is_its_filter_decimation_and_lsb(spec, odr, code, rng_dps):
    n = 1500
    src = FunctionSource(lambda t: 0.2 * np.sin(2 * np.pi * 3.0 * t), noise_rad_s=0.05, seed=7)
    sh = spec.output_shaping(odr, code)
    t0, counts = read_data_registers(spec, odr, code, rng_dps, src, n)
    d = sh.decimation
    x = src.rates(t0, n * d, sh.rate_hz)
    if sh.bandwidth_hz is None:
        y = x[::d]
    else:
        y = scipy_chain(x, sh.order, sh.bandwidth_hz, sh.rate_hz, d)
    lsb_per_dps = spec.range_for(rng_dps).lsb_per_dps
    ref = np.clip(np.rint(y * lsb_per_dps / DEG), -32768, 32767)
    diff = np.abs(counts - ref)
    assert diff.max() <= 1 and np.mean(diff == 0) > 0.999, (diff.max(), np.mean(diff == 0))
    # and the chain does something: the output is not the source sampled at the ODR
    # (white noise of σ 0.05 rad/s is ~370 counts; a low-pass leaves a fraction of it)
    raw = np.rint(src.rates(t0, n, odr) * lsb_per_dps / DEG)
    if sh.bandwidth_hz is not None:
        assert np.std(counts - raw) > 100, np.std(counts - raw)


def test_datasheet_settings_of_the_modelled_chains():
    """The chains the emulator builds from the register tables (datasheet values)."""
    # MPU-6050 RM §4.3: DLPF_CFG 3 = 42 Hz, gyro output rate 1 kHz; SMPLRT_DIV 9 -> 100 Hz
    assert chips.MPU6050.output_shaping(100.0, 3) == Shaping(1000.0, 42.0, 1, 10, 0.0)
    # DLPF_CFG 0: 256 Hz at 8 kHz
    assert chips.MPU6050.output_shaping(1000.0, 0) == Shaping(8000.0, 256.0, 1, 8, 0.0)
    # the register field the filter is read from: DLPF_CFG, or the BMI088's ODR code
    regs = chips.MPU6050.encode(250, 100.0, 5)
    assert chips.MPU6050.filter_code(lambda r: regs.get(r, 0)) == 5
    regs = chips.BMI088_GYRO.encode(250, 100.0, 0x07)
    assert chips.BMI088_GYRO.filter_code(lambda r: regs.get(r, 0)) == 0x07


def test_shaping_off_samples_the_source_at_the_odr():
    src = FunctionSource(lambda t: 0.2 * np.sin(2 * np.pi * 3.0 * t), noise_rad_s=0.05, seed=7)
    spec = chips.MPU6050
    clock = VirtualClock()
    dev = EmulatedGyro(spec, source=src)
    bus = EmulatedBus([dev], clock=clock)
    for w in spec.power_on:
        bus.write_byte_data(0x68, w.reg, w.value)
    for reg, val in spec.encode(250, 100.0, 3).items():
        bus.write_byte_data(0x68, reg, val)
    clock.sleep_until(dev._t0 + 1)
    raw = bus.read_i2c_block_data(0x68, spec.gyro_reg, 6)
    got = np.frombuffer(bytes(raw), dtype=">i2")
    want = np.rint(src.rates(dev._t0, 1, 100.0)[0] * 131.0 / DEG)
    np.testing.assert_array_equal(got, want)


def test_serial_array_anti_alias_filter_from_the_emulation_table():
    """[emulation.shaping] with odr = the serial array's rate: the oversampling ADC's
    decimation filter. The output's per-sample noise is the white input's through
    the filter (impulse-response energy from scipy), and the I2C chips' scenario
    does not take the table."""
    from scipy.signal import sosfilt

    from drivers.config import EmulationConf
    from drivers.serial import SerialConfig
    from hil.emulator import EmulatedArray

    conf = EmulationConf.from_dict({"scenario": "static",
                                    "shaping": {"rate": 4000.0, "bandwidth": 100.0, "order": 4}})
    assert conf.scenario.shaping is None
    sc = conf.scenario_for(SerialConfig(name="a", port="p", channels=4, rate=1000.0, units="rad/s"))
    assert (sc.shaping.rate_hz, sc.shaping.bandwidth_hz, sc.shaping.order, sc.shaping.decimation) == \
        (4000.0, 100.0, 4, 4)
    y = EmulatedArray(sc, gyros=4, seed=1).read(40_000)[0].values
    imp = np.zeros(20_000)
    imp[0] = 1.0
    energy = float(np.sum(sosfilt(butter(4, 100.0, fs=4000.0, output="sos"), imp) ** 2))
    want = sc.errors.arw * math.sqrt(4000.0 * energy)
    got = np.std(y - y.mean(axis=0), axis=0)
    assert np.all(np.abs(got / want - 1) < 0.05), got / want
    # without the table: white noise of N·√rate per sample at 1 kHz, 2.2× more
    plain = EmulationConf.from_dict({"scenario": "static"}).scenario_for(
        SerialConfig(name="a", port="p", channels=4, rate=1000.0, units="rad/s"))
    y0 = EmulatedArray(plain, gyros=4, seed=1).read(40_000)[0].values
    assert np.all(np.std(y0 - y0.mean(axis=0), axis=0) > 2 * want)


def test_held_output_batches_and_bad_rates():
    from hil.errors import BadInput
    from hil.shaping import HeldOutput

    sh = Shaping(rate_hz=200.0, bandwidth_hz=20.0, order=2, decimation=4)
    x = np.random.default_rng(2).standard_normal((2000, 2))
    whole = HeldOutput(sh, 100.0, 2).process(x)
    h = HeldOutput(sh, 100.0, 2)
    parts = np.vstack([h.process(x[a:b]) for a, b in ((0, 2), (2, 702), (702, 2000))])
    np.testing.assert_array_equal(parts, whole)
    ref = scipy_chain(x, 2, 20.0, 200.0, 4)           # the 50 Hz updates
    k = np.arange(1000)
    np.testing.assert_allclose(whole, ref[((k + 1) * 2 - 1) // 4], atol=1e-12)
    assert np.all(whole[0::2] == whole[1::2])         # each update read twice
    with pytest.raises(BadInput, match="integer multiple of the output data rate"):
        HeldOutput(Shaping(rate_hz=300.0, decimation=4), 100.0, 1)
    with pytest.raises(BadInput, match="integer multiple of the sample rate"):
        HeldOutput(Shaping(rate_hz=150.0), 100.0, 1)
