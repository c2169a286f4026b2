"""Each emulated chip matches the datasheet, seen from the bus (a driver's view).

Every expected number below is typed from the datasheet (document and
section in the comment), not taken from drivers/chips.py.
"""

import errno

import numpy as np
import pytest

from drivers import chips
from drivers.emulated import EmulatedBus, EmulatedGyro, EmulatedMux, FunctionSource, VirtualClock

DEG = np.pi / 180

# part, address, who-am-i register, value   (datasheet citation)
WHOAMI = [
    ("MPU-6050", 0x68, 0x75, 0x68),  # RM-MPU-6000A-00 §4.34
    ("MPU-6050", 0x69, 0x75, 0x68),  # AD0 high: WHO_AM_I still 0x68
    ("ICM-42688-P", 0x68, 0x75, 0x47),  # DS-000347 §14.53
    ("ICM-42688-P", 0x69, 0x75, 0x47),
    ("LSM6DSO", 0x6A, 0x0F, 0x6C),  # DS12140 §9.11
    ("LSM6DSO", 0x6B, 0x0F, 0x6C),
    ("BMI088-gyro", 0x68, 0x00, 0x0F),  # BST-BMI088-DS001 gyro register map GYRO_CHIP_ID
    ("BMI088-gyro", 0x69, 0x00, 0x0F),
    ("L3GD20H", 0x6A, 0x0F, 0xD7),  # DocID023469 §7.1
    ("L3GD20H", 0x6B, 0x0F, 0xD7),
]


def one(part, addr=None, source=None, **kw):
    clock = VirtualClock()
    dev = EmulatedGyro(part, addr, source=source, **kw)
    return EmulatedBus([dev], clock=clock), dev, clock


@pytest.mark.parametrize("part,addr,reg,value", WHOAMI)
def test_whoami(part, addr, reg, value):
    bus, _, _ = one(part, addr)
    assert bus.read_byte_data(addr, reg) == value


@pytest.mark.parametrize("part,addr", [("MPU-6050", 0x6A), ("LSM6DSO", 0x68), ("L3GD20H", 0x69),
                                       ("BMI088-gyro", 0x6B), ("ICM-42688-P", 0x70)])
def test_impossible_address_rejected(part, addr):
    with pytest.raises(ValueError):
        EmulatedGyro(part, addr)


# reset values of registers the driver uses (datasheet register tables)
RESET = [
    ("MPU-6050", 0x6B, 0x40),  # PWR_MGMT_1 (RM §3: only PWR_MGMT_1 and WHO_AM_I non-zero)
    ("MPU-6050", 0x1B, 0x00), ("MPU-6050", 0x1A, 0x00), ("MPU-6050", 0x6A, 0x00),
    ("ICM-42688-P", 0x4F, 0x06),  # GYRO_CONFIG0: ±2000 dps, 1 kHz (DS-000347 §14.34)
    ("ICM-42688-P", 0x52, 0x11),  # GYRO_ACCEL_CONFIG0 (§14.37)
    ("ICM-42688-P", 0x4C, 0x30),  # INTF_CONFIG0 (§14.31)
    ("ICM-42688-P", 0x4E, 0x00),  # PWR_MGMT0: sensors off
    ("LSM6DSO", 0x12, 0x04),  # CTRL3_C: IF_INC (DS12140 §9.14)
    ("LSM6DSO", 0x11, 0x00), ("LSM6DSO", 0x0A, 0x00),
    ("BMI088-gyro", 0x0F, 0x00),  # GYRO_RANGE ±2000
    ("BMI088-gyro", 0x10, 0x80),  # GYRO_BANDWIDTH
    ("BMI088-gyro", 0x11, 0x00),  # GYRO_LPM1 normal
    ("L3GD20H", 0x20, 0x07),  # CTRL1: power-down, XYZ enabled (DocID023469 §7.2)
    ("L3GD20H", 0x23, 0x00),
]


@pytest.mark.parametrize("part,reg,value", RESET)
def test_reset_values(part, reg, value):
    bus, dev, _ = one(part)
    assert bus.read_byte_data(dev.address, reg) == value


CONST = 100.0 * DEG  # 100 °/s on every axis, +, -, and + again


def const_source(dps=(100.0, -100.0, 50.0)):
    v = np.array(dps) * DEG
    return FunctionSource(lambda t: np.tile(v, (t.shape[0], 1)))


# part, config writes, data register, byte order, LSB/(°/s)   (datasheet)
SENS = [
    # MPU-6050: wake (PWR_MGMT_1=1), FS_SEL in GYRO_CONFIG[4:3]; PS-MPU-6000A §6.1
    ("MPU-6050", [(0x6B, 0x01), (0x1A, 0x01), (0x1B, 0 << 3)], 0x43, ">", 131.0),
    ("MPU-6050", [(0x6B, 0x01), (0x1A, 0x01), (0x1B, 1 << 3)], 0x43, ">", 65.5),
    ("MPU-6050", [(0x6B, 0x01), (0x1A, 0x01), (0x1B, 2 << 3)], 0x43, ">", 32.8),
    ("MPU-6050", [(0x6B, 0x01), (0x1A, 0x01), (0x1B, 3 << 3)], 0x43, ">", 16.4),
    # ICM-42688-P: PWR_MGMT0 GYRO_MODE=LN, GYRO_CONFIG0 FS_SEL[7:5] | ODR 1 kHz (6); §3.1
    ("ICM-42688-P", [(0x4E, 0x0C), (0x4F, (0 << 5) | 6)], 0x25, ">", 16.4),
    ("ICM-42688-P", [(0x4E, 0x0C), (0x4F, (2 << 5) | 6)], 0x25, ">", 65.5),
    ("ICM-42688-P", [(0x4E, 0x0C), (0x4F, (3 << 5) | 6)], 0x25, ">", 131.0),
    ("ICM-42688-P", [(0x4E, 0x0C), (0x4F, (4 << 5) | 6)], 0x25, ">", 262.0),
    # LSM6DSO: CTRL2_G ODR 104 Hz (0x4) | FS; G_So mdps/LSB (DS12140 §4.1 table 2)
    ("LSM6DSO", [(0x11, 0x40 | 0x02)], 0x22, "<", 1000 / 4.375),  # FS_125
    ("LSM6DSO", [(0x11, 0x40 | 0x00)], 0x22, "<", 1000 / 8.75),
    ("LSM6DSO", [(0x11, 0x40 | 0x04)], 0x22, "<", 1000 / 17.5),
    ("LSM6DSO", [(0x11, 0x40 | 0x08)], 0x22, "<", 1000 / 35.0),
    ("LSM6DSO", [(0x11, 0x40 | 0x0C)], 0x22, "<", 1000 / 70.0),
    # BMI088 gyro: GYRO_RANGE codes, resolution LSB/(°/s); ODR 1 kHz code 0x02
    ("BMI088-gyro", [(0x10, 0x02), (0x0F, 0x00)], 0x02, "<", 16.384),
    ("BMI088-gyro", [(0x10, 0x02), (0x0F, 0x02)], 0x02, "<", 65.536),
    ("BMI088-gyro", [(0x10, 0x02), (0x0F, 0x04)], 0x02, "<", 262.144),
    # L3GD20H: CTRL1 DR=800 Hz, PD, XYZ; CTRL4 FS; So mdps/digit (DocID023469 §2.1 table 3)
    ("L3GD20H", [(0x20, 0xCF), (0x23, 0x00)], 0x28 | 0x80, "<", 1000 / 8.75),
    ("L3GD20H", [(0x20, 0xCF), (0x23, 0x10)], 0x28 | 0x80, "<", 1000 / 17.5),
    ("L3GD20H", [(0x20, 0xCF), (0x23, 0x20)], 0x28 | 0x80, "<", 1000 / 70.0),
]


@pytest.mark.parametrize("part,writes,reg,order,lsb", SENS)
def test_data_register_byte_order_and_sensitivity(part, writes, reg, order, lsb):
    dps = np.array([100.0, -100.0, 50.0])
    if lsb > 200:  # keep inside the ±125 °/s range
        dps = dps / 2
    bus, dev, clock = one(part, source=const_source(tuple(dps)))
    for r, v in writes:
        bus.write_byte_data(dev.address, r, v)
    clock.advance(50_000_000)
    raw = bytes(bus.read_i2c_block_data(dev.address, reg, 6))
    counts = np.frombuffer(raw, ">i2" if order == ">" else "<i2")
    np.testing.assert_array_equal(counts, np.rint(dps * lsb).astype(int))


def test_counts_saturate_at_the_range():
    # 300 °/s on a ±250 °/s MPU-6050: clipped at +32767 / -32768
    bus, dev, clock = one("MPU-6050", source=const_source((300.0, -300.0, 10.0)))
    for r, v in [(0x6B, 0x01), (0x1A, 0x01), (0x1B, 0x00)]:
        bus.write_byte_data(0x68, r, v)
    clock.advance(10_000_000)
    c = np.frombuffer(bytes(bus.read_i2c_block_data(0x68, 0x43, 6)), ">i2")
    assert list(c) == [32767, -32768, 1310]


def _rate_after(bus, dev, clock, writes, count_reg_read, ms=100):
    for r, v in writes:
        bus.write_byte_data(dev.address, r, v)
    t0 = clock.now_ns()
    clock.advance(ms * 1_000_000)
    return count_reg_read(bus) / ((clock.now_ns() - t0) / 1e9)


# ODR encodings: samples entering the FIFO per second
@pytest.mark.parametrize("smplrt_div,dlpf,odr", [
    (0, 1, 1000), (1, 1, 500), (9, 1, 100), (7, 0, 1000), (0, 0, 8000)])  # RM §4.2 / §4.3
def test_mpu6050_odr(smplrt_div, dlpf, odr):
    bus, dev, clock = one("MPU-6050")
    writes = [(0x6B, 0x01), (0x19, smplrt_div), (0x1A, dlpf), (0x6A, 0x04), (0x23, 0x70), (0x6A, 0x40)]
    ms = 20 if odr == 8000 else 100

    def count(b):
        c = b.read_i2c_block_data(0x68, 0x72, 2)
        return (c[0] << 8 | c[1]) / 6  # FIFO_COUNT in bytes, 6 per gyro sample
    rate = _rate_after(bus, dev, clock, writes, count, ms)
    assert abs(rate - odr) <= 1000 / ms + 1e-9


@pytest.mark.parametrize("code,odr", [(0x6, 1000), (0x5, 2000), (0x7, 200), (0x8, 100), (0xF, 500)])
def test_icm42688_odr(code, odr):  # DS-000347 §14.34 GYRO_ODR
    bus, dev, clock = one("ICM-42688-P")
    writes = [(0x4E, 0x0C), (0x4F, code), (0x5F, 0x06), (0x16, 0x40)]

    def count(b):
        c = b.read_i2c_block_data(0x68, 0x2E, 2)
        return (c[0] << 8 | c[1]) / 8  # packet 2: 8 bytes
    rate = _rate_after(bus, dev, clock, writes, count, 100)
    assert abs(rate - odr) <= 10 + 1e-9


@pytest.mark.parametrize("code,odr", [(0x3, 52), (0x4, 104), (0x6, 416), (0x7, 833)])
def test_lsm6dso_odr(code, odr):  # DS12140 §9.13 ODR_G, §9.4 BDR_GY, §9.5 continuous = 110
    bus, dev, clock = one("LSM6DSO")
    writes = [(0x11, code << 4), (0x09, code << 4), (0x0A, 0x06)]

    def count(b):
        c = b.read_i2c_block_data(0x6A, 0x3A, 2)
        return c[0] | (c[1] & 0x03) << 8  # DIFF_FIFO in words
    rate = _rate_after(bus, dev, clock, writes, count, 400)
    assert abs(rate - odr) <= 2.5 + 1e-9


@pytest.mark.parametrize("code,odr", [(0x02, 1000), (0x03, 400), (0x05, 100), (0x07, 100)])
def test_bmi088_odr(code, odr):  # GYRO_BANDWIDTH table; FIFO_CONFIG_1 stream = 0x80
    bus, dev, clock = one("BMI088-gyro")
    writes = [(0x10, code), (0x3E, 0x80)]

    def count(b):
        return b.read_byte_data(0x68, 0x0E) & 0x7F  # frame counter
    rate = _rate_after(bus, dev, clock, writes, count, 90)
    assert abs(rate - odr) <= 1000 / 90 + 1e-9


@pytest.mark.parametrize("dr,odr", [(0b00, 100), (0b01, 200), (0b10, 400), (0b11, 800)])
def test_l3gd20h_odr_via_data_ready(dr, odr):  # DocID023469 §7.2 table 21 (LOW_ODR = 0)
    bus, dev, clock = one("L3GD20H")
    bus.write_byte_data(0x6A, 0x20, (dr << 6) | 0x0F)
    seen = 0
    step = 100_000  # poll STATUS every 0.1 ms for 0.1 s
    for _ in range(1000):
        clock.advance(step)
        b = bus.read_i2c_block_data(0x6A, 0x27 | 0x80, 7)  # STATUS + OUT_X_L..OUT_Z_H
        if b[0] & 0x08:  # ZYXDA
            seen += 1
        assert not b[0] & 0x80  # ZYXOR never set when polled faster than ODR
    assert abs(seen - odr * 0.1) <= 1


def test_l3gd20h_needs_the_autoincrement_bit():
    bus, dev, clock = one("L3GD20H", source=const_source((10, 20, 30)))
    bus.write_byte_data(0x6A, 0x20, 0xCF)
    clock.advance(10_000_000)
    same = bus.read_i2c_block_data(0x6A, 0x28, 6)  # sub-address bit 7 clear: no increment
    assert len(set(same)) == 1


def test_l3gd20h_overrun_flag_when_polled_slower_than_odr():
    bus, dev, clock = one("L3GD20H")
    bus.write_byte_data(0x6A, 0x20, 0xCF)
    clock.advance(10_000_000)
    bus.read_i2c_block_data(0x6A, 0xA8, 6)
    clock.advance(3_000_000)  # 2.4 samples at 800 Hz
    assert bus.read_byte_data(0x6A, 0x27) & 0x88 == 0x88  # ZYXOR | ZYXDA


def test_fifo_sample_formats():
    """Bytes inside each FIFO, from a driver's view."""
    src = const_source((100.0, -100.0, 50.0))
    # MPU-6050: XG/YG/ZG in FIFO: 6 bytes, big-endian X Y Z (RM §4.33)
    bus, dev, clock = one("MPU-6050", source=src)
    for r, v in [(0x6B, 1), (0x1A, 1), (0x1B, 0x08), (0x6A, 4), (0x23, 0x70), (0x6A, 0x40)]:
        bus.write_byte_data(0x68, r, v)
    clock.advance(5_000_000)
    c = np.frombuffer(bytes(bus.read_i2c_block_data(0x68, 0x74, 6)), ">i2")
    assert list(c) == [6550, -6550, 3275]  # 65.5 LSB/(°/s)
    # ICM-42688-P packet 2: header 0x20 (HEADER_GYRO), X1 X0 Y1 Y0 Z1 Z0, temp (DS-000347 §6.1)
    bus, dev, clock = one("ICM-42688-P", source=src)
    for r, v in [(0x4E, 0x0C), (0x4F, (1 << 5) | 6), (0x5F, 0x06), (0x16, 0x40)]:
        bus.write_byte_data(0x68, r, v)
    clock.advance(5_000_000)
    p = bytes(bus.read_i2c_block_data(0x68, 0x30, 8))
    assert p[0] & 0xE0 == 0x20
    assert list(np.frombuffer(p[1:7], ">i2")) == [3280, -3280, 1640]  # 32.8 LSB/(°/s)
    # LSM6DSO word: TAG (0x01 << 3 = gyro NC), X_L X_H Y_L Y_H Z_L Z_H (DS12140 §6.5.7, §9.80)
    bus, dev, clock = one("LSM6DSO", source=src)
    for r, v in [(0x11, 0x44), (0x09, 0x40), (0x0A, 0x06)]:  # 104 Hz, ±500 dps
        bus.write_byte_data(0x6A, r, v)
    clock.advance(30_000_000)
    w = bytes(bus.read_i2c_block_data(0x6A, 0x78, 14))  # two words, address wraps
    assert w[0] >> 3 == 0x01 and w[7] >> 3 == 0x01
    assert list(np.frombuffer(w[1:7], "<i2")) == [5714, -5714, 2857]  # 1000/17.5
    # BMI088 gyro frame: X_LSB X_MSB Y.. Z.. (FIFO_DATA 0x3F)
    bus, dev, clock = one("BMI088-gyro", source=src)
    for r, v in [(0x0F, 0x01), (0x10, 0x02), (0x3E, 0x80)]:
        bus.write_byte_data(0x68, r, v)
    clock.advance(5_000_000)
    assert list(np.frombuffer(bytes(bus.read_i2c_block_data(0x68, 0x3F, 6)), "<i2")) == \
        [3277, -3277, 1638]  # 32.768 LSB/(°/s)


def test_fifo_capacities():
    """Overflow happens at the datasheet FIFO size (flag set, count pinned)."""
    # MPU-6050: 1024 bytes (PS §7.17), INT_STATUS.FIFO_OFLOW_INT bit 4
    bus, dev, clock = one("MPU-6050")
    for r, v in [(0x6B, 1), (0x1A, 1), (0x6A, 4), (0x23, 0x70), (0x6A, 0x40)]:
        bus.write_byte_data(0x68, r, v)
    clock.advance(200_000_000)
    c = bus.read_i2c_block_data(0x68, 0x72, 2)
    assert c[0] << 8 | c[1] == 1024
    assert bus.read_byte_data(0x68, 0x3A) & 0x10
    assert not bus.read_byte_data(0x68, 0x3A) & 0x10  # cleared on read
    # BMI088 gyro: 100 frames, FIFO_STATUS.fifo_overrun bit 7
    bus, dev, clock = one("BMI088-gyro")
    for r, v in [(0x10, 0x02), (0x3E, 0x80)]:
        bus.write_byte_data(0x68, r, v)
    clock.advance(150_000_000)
    assert bus.read_byte_data(0x68, 0x0E) == 0x80 | 100
    # LSM6DSO: 512 words (3 kbyte), FIFO_STATUS2 FIFO_OVR_IA
    bus, dev, clock = one("LSM6DSO")
    for r, v in [(0x11, 0x70), (0x09, 0x70), (0x0A, 0x06)]:  # 833 Hz
        bus.write_byte_data(0x6A, r, v)
    clock.advance(1_000_000_000)
    s = bus.read_i2c_block_data(0x6A, 0x3A, 2)
    assert (s[0] | (s[1] & 3) << 8) == 512 and s[1] & 0x40
    # ICM-42688-P: 2048 bytes = 256 packets of 8; INT_STATUS FIFO_FULL bit 1
    bus, dev, clock = one("ICM-42688-P")
    for r, v in [(0x4E, 0x0C), (0x4F, 0x06), (0x5F, 0x06), (0x16, 0x40)]:
        bus.write_byte_data(0x68, r, v)
    clock.advance(400_000_000)
    s = bus.read_i2c_block_data(0x68, 0x2D, 3)
    assert s[0] & 0x02 and (s[1] << 8 | s[2]) == 2048


def test_soft_resets_restore_reset_values():
    cases = [("MPU-6050", 0x1B, 0x18, 0x6B, 0x80, 0x00),  # DEVICE_RESET
             ("ICM-42688-P", 0x4F, 0x26, 0x11, 0x01, 0x06),  # SOFT_RESET_CONFIG
             ("LSM6DSO", 0x11, 0x4C, 0x12, 0x01, 0x00),  # SW_RESET
             ("BMI088-gyro", 0x0F, 0x03, 0x14, 0xB6, 0x00),  # softreset 0xB6
             ("L3GD20H", 0x23, 0x20, 0x39, 0x04, 0x00)]  # SW_RES
    for part, reg, val, rreg, rval, expect in cases:
        bus, dev, clock = one(part)
        bus.write_byte_data(dev.address, reg, val)
        assert bus.read_byte_data(dev.address, reg) == val
        bus.write_byte_data(dev.address, rreg, rval)
        assert bus.read_byte_data(dev.address, reg) == expect, part


def test_tca9548a_control_register():
    # SCPS207F §8.5.4: one control byte, bit n = channel n, several at once, 0 at reset
    clock = VirtualClock()
    a = EmulatedGyro("MPU-6050", 0x68, mux=(0x70, 0))
    b = EmulatedGyro("MPU-6050", 0x69, mux=(0x70, 5))
    bus = EmulatedBus([a, b], [EmulatedMux(0x70)], clock=clock)
    assert bus.read_byte(0x70) == 0x00
    with pytest.raises(OSError) as e:
        bus.read_byte_data(0x68, 0x75)
    assert e.value.errno == errno.ENXIO
    bus.write_byte(0x70, 0x21)  # channels 0 and 5
    assert bus.read_byte(0x70) == 0x21
    assert bus.read_byte_data(0x68, 0x75) == 0x68 and bus.read_byte_data(0x69, 0x75) == 0x68
    bus.write_byte(0x70, 0x20)
    with pytest.raises(OSError):
        bus.read_byte_data(0x68, 0x75)


def test_every_part_table_is_consistent():
    for spec in chips.PARTS.values():
        assert spec.whoami == spec.reset_values[spec.whoami_reg]
        assert len(spec.addresses) == 2
        for r in spec.ranges:
            # sensitivity x full scale fits in int16 (within 0.2 %)
            assert r.dps * r.lsb_per_dps <= 32768 * 1.002


# --------------------------------------------------------------------------- output filters


@pytest.mark.parametrize("part,odr,code,bw,rate,dec", [
    (chips.MPU6050, 100.0, 3, 42, 1000.0, 10),      # RM §4.3: DLPF_CFG 3 = 42 Hz at 1 kHz
    (chips.MPU6050, 1000.0, 0, 256, 8000.0, 8),     # DLPF_CFG 0 = 256 Hz at 8 kHz
    (chips.ICM42688P, 1000.0, None, 250.0, 1000.0, 1),   # reset: ODR/4
    (chips.ICM42688P, 200.0, 5, 25.0, 400.0, 2),    # max(400, ODR)/16
    (chips.BMI088_GYRO, 100.0, 0x05, 12, 100.0, 1),
    (chips.BMI088_GYRO, 200.0, 0x04, 23, 200.0, 1),
    (chips.L3GD20H, 100.0, None, 12.5, 100.0, 1),   # table 21: DR 00, BW 00
    (chips.L3GD20H, 400.0, 3, 110, 400.0, 1),
])
def test_output_shaping_follows_the_datasheet_tables(part, odr, code, bw, rate, dec):
    sh = part.output_shaping(odr, code)
    assert (sh.bandwidth_hz, sh.rate_hz, sh.decimation) == (bw, rate, dec)
    assert sh.odr_hz == odr


def test_shaper_matches_scipy_and_is_block_invariant():
    from scipy.signal import sosfilt, sosfilt_zi

    from hil.shaping import Shaper, butterworth_sos

    sh = chips.ICM42688P.output_shaping(200.0, 5, range_dps=250)
    x = np.random.default_rng(3).standard_normal((5000, 3)) * 0.01
    sos = butterworth_sos(sh.order, sh.bandwidth_hz, sh.rate_hz)
    zi = sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]       # (sections, 2, channels)
    ref = sosfilt(sos, x, axis=0, zi=zi)[0]
    ref = np.rint(ref[::sh.decimation] / sh.lsb) * sh.lsb
    whole = Shaper(sh, 3).process(x)
    s = Shaper(sh, 3)
    parts = np.concatenate([s.process(x[a:b]) for a, b in ((0, 7), (7, 1001), (1001, 5000))])
    assert np.array_equal(whole, parts)
    assert np.max(np.abs(whole - ref)) <= sh.lsb * 1.0001      # rounding ties aside, the same samples
    assert np.mean(whole == ref) > 0.999
