"""Register maps of the supported I2C gyroscopes and the TCA9548A mux, as data.

DESIGN.md §5 and §9: every chip is declared once, here, and both the drivers
(:mod:`drivers.i2c`) and the emulator (:mod:`drivers.emulated`) read these
tables.  One :class:`ChipSpec` per part; nothing elsewhere branches on a part
name — behaviour differences are fields of the table (FIFO or not, frame
layout, byte order, what a full FIFO does, how the ODR is encoded).

Register fields follow the ``RWBits(width, register, shift)`` idea of
Adafruit's CircuitPython drivers: :class:`Bits` names ``width`` bits of
register ``reg`` starting at bit ``shift``.

Each table carries the datasheet document and section it was typed from.
Facts that could not be confirmed from a datasheet are marked
``UNCONFIRMED`` in a comment (also listed in docs/chips.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

DEG = math.pi / 180.0


# --------------------------------------------------------------------------- fields


@dataclass(frozen=True)
class Bits:
    """``width`` bits of register ``reg`` starting at bit ``shift`` (RWBits)."""

    reg: int
    shift: int
    width: int

    @property
    def mask(self) -> int:
        return ((1 << self.width) - 1) << self.shift

    def get(self, regval: int) -> int:
        return (regval & self.mask) >> self.shift

    def put(self, regval: int, value: int) -> int:
        if not 0 <= value < (1 << self.width):
            raise ValueError(f"value {value} does not fit {self.width} bits")
        return (regval & ~self.mask & 0xFF) | (value << self.shift)


@dataclass(frozen=True)
class Write:
    """One register write of a sequence; ``delay_ns`` is waited after it."""

    reg: int
    value: int
    delay_ns: int = 0


@dataclass(frozen=True)
class Range:
    """A full-scale range: ±``dps`` °/s, code for the range field, LSB per °/s."""

    dps: float
    code: int
    lsb_per_dps: float

    @property
    def rad_per_lsb(self) -> float:
        return DEG / self.lsb_per_dps


@dataclass(frozen=True)
class Odr:
    """An output data rate and its code (for chips that encode it directly).

    ``bw_hz`` is set where the same code also fixes the filter (BMI088).
    """

    hz: float
    code: int
    bw_hz: float | None = None


@dataclass(frozen=True)
class Lpf:
    """A digital low-pass setting.

    Bandwidth is either fixed (``bw_hz``) or ``max(floor_hz, odr) / divisor``
    (ICM-42688-P UI filter).  ``base_hz`` is the internal sample rate that a
    sample-rate divider divides (MPU-6050: 8 kHz with the DLPF off, 1 kHz on).
    """

    code: int
    bw_hz: float | None = None
    divisor: float | None = None
    floor_hz: float = 0.0
    base_hz: float | None = None
    by_odr: tuple = ()  # ((odr_hz, bw_hz), ...) where the cut-off depends on the ODR
    delay_ms: float | None = None  # datasheet delay of the filter, where given

    def bandwidth(self, odr_hz: float) -> float | None:
        if self.bw_hz is not None:
            return self.bw_hz
        for odr, bw in self.by_odr:
            if abs(odr - odr_hz) < 1e-6:
                return bw
        if self.divisor is not None:
            return max(self.floor_hz, odr_hz) / self.divisor
        return None


@dataclass(frozen=True)
class Fifo:
    """How a chip's FIFO is driven and what is inside it.

    count:        bytes holding the fill level (``count_reg``, ``count_len``,
                  byte order ``count_order``, value mask ``count_mask``),
                  counted in ``count_unit`` ("bytes" or "frames").
    data_reg:     the register that streams FIFO bytes (no auto-increment, or
                  wrapping inside the output word as on the LSM6DSO).
    frame:        bytes per gyro sample in the FIFO; ``gyro_at`` is the offset
                  of X_H/X_L.. inside the frame; a gyro frame has
                  ``frame[tag_at] & tag_mask == tag_value`` (header or tag).
    capacity:     FIFO size in ``count_unit`` units (bytes or frames).
    overflow:     (register, mask) of the overflow/full flag;
                  ``overflow_clear_on_read`` tells whether reading clears it.
    on_full:      what the FIFO mode used by the driver does when full:
                  "drop_oldest" (oldest data overwritten), "drop_new" (new
                  samples discarded while full).  ``byte_granular``: the
                  oldest *bytes* are dropped (MPU-6050), so frames misalign.
    enable:       writes that start the gyro FIFO in the driver's mode.
    flush:        writes that empty it (and clear the overflow flag).
    active_when:  (Bits, value) pairs that must all hold for the FIFO to run
                  (what the emulator checks after every write).
    batch_bits:   a batch-rate field the driver sets to the gyro ODR code and
                  that must be non-zero for gyro samples to enter (LSM6DSO).
    mode_bits:    the FIFO mode field; ``modes`` maps its values to on-full
                  behaviours ("bypass", "drop_oldest", "drop_new", "halt").
    flush_bits:   a self-clearing bit that flushes the FIFO when written 1.
    flush_on_write: a register whose every write empties the FIFO (BMI088).
    watermark:    fields holding the watermark, low bits first.
    empty_byte:   what a read of an empty FIFO returns (None: the last byte
                  read again, MPU-6050).
    """

    count_reg: int
    count_len: int
    count_order: str
    count_mask: int
    count_unit: str
    data_reg: int
    frame: int
    gyro_at: int
    capacity: int
    overflow: tuple[int, int]
    overflow_clear_on_read: bool
    on_full: str
    enable: tuple[Write, ...]
    flush: tuple[Write, ...]
    active_when: tuple[tuple[Bits, int], ...]
    mode_bits: Bits | None
    modes: dict
    flush_bits: Bits | None = None
    flush_on_write: int | None = None
    byte_granular: bool = False
    tag_at: int | None = None
    tag_mask: int = 0xFF
    tag_value: int | None = None
    frame_fill: tuple[tuple[int, int], ...] = ()  # constant bytes of a gyro frame
    watermark: tuple[Bits, ...] = ()
    empty_byte: int | None = 0x00
    lost_count_reg: int | None = None  # little-endian 16-bit lost-packet counter
    batch_bits: Bits | None = None

    @property
    def capacity_bytes(self) -> int:
        return self.capacity if self.count_unit == "bytes" else self.capacity * self.frame


@dataclass(frozen=True)
class Part:
    """What every I2C part table starts with: name, vendor, the datasheet it was
    typed from, the addresses it can have."""

    part: str
    vendor: str
    datasheet: str
    addresses: tuple[int, ...]


@dataclass(frozen=True)
class ChipSpec(Part):
    """Everything the driver and the emulator need to know about one gyro part."""

    whoami_reg: int
    whoami: int
    reset_values: dict  # {register: power-on value} for every register used
    gyro_reg: int  # X high/low, Y, Z: 6 bytes
    byteorder: str  # ">" big-endian (high byte first), "<" little-endian
    range_bits: Bits
    ranges: tuple[Range, ...]
    odr_bits: Bits | None
    odrs: tuple[Odr, ...]
    lpf_bits: Bits | None
    lpfs: tuple[Lpf, ...]
    divider_bits: Bits | None  # sample-rate divider: odr = lpf.base_hz / (1 + div)
    drdy: tuple[int, int]  # (status register, data-ready mask)
    drdy_clear_on_read: bool  # status bits clear when the status register is read
    overrun: tuple[int, int] | None  # (register, mask) "data overwritten" (no FIFO)
    reset: tuple[Write, ...]  # soft reset (registers back to reset values)
    power_on: tuple[Write, ...]  # wake the gyro after reset (before config)
    config_regs: tuple[int, ...]  # registers the driver composes and writes
    config_fixed: dict = field(default_factory=dict)  # bits always set in config regs
    fifo: Fifo | None = None
    autoinc_bit: int = 0  # sub-address bit that enables auto-increment (L3GD20H)
    start_delay_ns: int = 0  # gyro start-up after configuration
    readonly_bits: dict = field(default_factory=dict)  # {reg: bits that read as 1}
    run_when: tuple = ()  # (Bits, value) pairs that hold while the gyro is sampling
    lpf_order: int = 1  # order of the modelled output low-pass (docs/chips.md)
    lpf_default: int | None = None  # low-pass code after reset (None: fixed by the ODR code)
    max_i2c_hz: int = 400_000  # fastest SCL clock the part's I2C interface supports

    # ---- helpers shared by driver and emulator (no per-part branches) ----

    def range_for(self, dps: float) -> Range:
        for r in self.ranges:
            if abs(r.dps - dps) < 1e-9:
                return r
        raise ValueError(f"{self.part}: no ±{dps} °/s range "
                         f"(have {', '.join(_fmt(r.dps) for r in self.ranges)})")

    def range_from_code(self, code: int) -> Range | None:
        for r in self.ranges:
            if r.code == code:
                return r
        return None

    def lpf_from_code(self, code: int) -> Lpf | None:
        for f in self.lpfs:
            if f.code == code:
                return f
        return None

    def supported_odrs(self) -> tuple[float, ...]:
        """Every ODR the part can be configured for (sorted)."""
        if self.divider_bits is None:
            return tuple(sorted({o.hz for o in self.odrs}))
        rates = set()
        for f in self.lpfs:
            for div in range(0, 1 << self.divider_bits.width):
                r = f.base_hz / (1 + div)
                if r >= 4.0 and abs(r - round(r)) < 1e-9:
                    rates.add(float(round(r)))
        return tuple(sorted(rates))

    def encode(self, range_dps: float, odr_hz: float, lpf: int | None = None) -> dict:
        """Register values {reg: value} for a range, ODR and LPF code.

        Starts from the reset values of :attr:`config_regs`, so the result
        is the full content of each configuration register.
        """
        regs = {r: self.reset_values.get(r, 0) for r in self.config_regs}
        for r, bits in self.config_fixed.items():
            regs[r] |= bits
        rng = self.range_for(range_dps)
        regs[self.range_bits.reg] = self.range_bits.put(regs[self.range_bits.reg], rng.code)
        if self.divider_bits is not None:
            choices = [f for f in self.lpfs if lpf is None or f.code == lpf]
            if not choices:
                raise ValueError(f"{self.part}: no low-pass code {lpf}")
            # widest filter below Nyquist of the chosen ODR (DLPF on), else any
            choices.sort(key=lambda f: (f.base_hz != 1000.0, -(f.bw_hz or 0)))
            feasible = []
            for f in choices:
                div = f.base_hz / odr_hz - 1
                if div >= 0 and abs(div - round(div)) < 1e-9 and div < (1 << self.divider_bits.width):
                    feasible.append((f, int(round(div))))
            good = [c for c in feasible if lpf is not None or (c[0].bw_hz or 1e12) < odr_hz / 2]
            pick = (good or feasible)[:1]
            for f, div in pick:
                regs[self.lpf_bits.reg] = self.lpf_bits.put(regs[self.lpf_bits.reg], f.code)
                regs[self.divider_bits.reg] = self.divider_bits.put(regs[self.divider_bits.reg], div)
                return regs
            raise ValueError(f"{self.part}: ODR {_fmt(odr_hz)} Hz is not reachable "
                             f"(supported: {', '.join(_fmt(o) for o in self.supported_odrs())})")
        odr = [o for o in self.odrs if abs(o.hz - odr_hz) < 1e-6]
        if not odr:
            raise ValueError(f"{self.part}: ODR {_fmt(odr_hz)} Hz is not supported "
                             f"(supported: {', '.join(_fmt(o) for o in self.supported_odrs())})")
        if lpf is not None and self.lpf_bits is None:
            odr = [o for o in odr if o.code == lpf] or odr
        regs[self.odr_bits.reg] = self.odr_bits.put(regs[self.odr_bits.reg], odr[0].code)
        if self.lpf_bits is not None and lpf is not None:
            if self.lpf_from_code(lpf) is None:
                raise ValueError(f"{self.part}: no low-pass code {lpf}")
            regs[self.lpf_bits.reg] = self.lpf_bits.put(regs[self.lpf_bits.reg], lpf)
        return regs

    def output_shaping(self, odr_hz: float, lpf: int | None = None, range_dps: float | None = None):
        """The part's output chain at an ODR and low-pass code (default: the reset
        code) as :class:`hil.shaping.Shaping` in rad/s: the modelled low-pass at
        the rate it runs at, the decimation to the ODR and the range's LSB."""
        from hil.shaping import Shaping

        code = self.lpf_default if lpf is None else lpf
        rate, bw = float(odr_hz), None
        if self.lpf_bits is None:  # the ODR code fixes the filter (BMI088)
            cands = [o for o in self.odrs if abs(o.hz - odr_hz) < 1e-6 and (lpf is None or o.code == lpf)]
            bw = cands[0].bw_hz if cands else None
        else:
            f = self.lpf_from_code(code) if code is not None else None
            if f is not None:
                bw = f.bandwidth(odr_hz)
                if f.base_hz is not None:
                    rate = float(f.base_hz)
                elif f.floor_hz > odr_hz:
                    rate = float(f.floor_hz)
        dec = max(1, int(round(rate / odr_hz)))
        if abs(rate / odr_hz - dec) > 1e-9:
            rate, dec = float(odr_hz), 1
        if bw is not None and not bw < 0.45 * rate:
            bw = None  # at or above the Nyquist rate of the filter: the output aliases, unfiltered
        lsb = self.range_for(range_dps).rad_per_lsb if range_dps is not None else 0.0
        return Shaping(rate_hz=rate, bandwidth_hz=bw, order=self.lpf_order, decimation=dec, lsb=lsb)

    def filter_code(self, read_reg) -> int | None:
        """The code that sets the output low-pass in the registers (``read_reg(reg)``):
        the LPF field, or the ODR field where the ODR code fixes the filter (BMI088);
        the argument ``output_shaping`` takes as ``lpf``."""
        bits = self.lpf_bits if self.lpf_bits is not None else self.odr_bits
        return None if bits is None else bits.get(read_reg(bits.reg))

    def decode(self, read_reg) -> tuple[Range | None, float | None, Lpf | None]:
        """(range, ODR in Hz or None when off, lpf) from a register reader."""
        rng = self.range_from_code(self.range_bits.get(read_reg(self.range_bits.reg)))
        lpf = None
        if self.lpf_bits is not None:
            lpf = self.lpf_from_code(self.lpf_bits.get(read_reg(self.lpf_bits.reg)))
        if self.divider_bits is not None:
            if lpf is None or lpf.base_hz is None:
                return rng, None, lpf
            return rng, lpf.base_hz / (1 + self.divider_bits.get(read_reg(self.divider_bits.reg))), lpf
        code = self.odr_bits.get(read_reg(self.odr_bits.reg))
        for o in self.odrs:
            if o.code == code:
                return rng, o.hz, lpf
        return rng, None, lpf


def _fmt(x: float) -> str:
    return f"{x:g}"


# =========================================================================== MPU-6050
# InvenSense PS-MPU-6000A-00 Rev 3.4 (product spec) and RM-MPU-6000A-00 Rev 4.2
# (register map).  Registers used (RM §3 register table):
MPU6050_SMPLRT_DIV = 0x19  # RM §4.2: sample rate = gyro output rate / (1 + SMPLRT_DIV)
MPU6050_CONFIG = 0x1A  # RM §4.3: DLPF_CFG [2:0]
MPU6050_GYRO_CONFIG = 0x1B  # RM §4.4: FS_SEL [4:3]
MPU6050_FIFO_EN = 0x23  # RM §4.7: XG 6, YG 5, ZG 4
MPU6050_INT_STATUS = 0x3A  # RM §4.16: FIFO_OFLOW_INT 4, DATA_RDY_INT 0 (cleared on read)
MPU6050_GYRO_XOUT_H = 0x43  # RM §4.19: X_H X_L Y_H Y_L Z_H Z_L, big-endian
MPU6050_USER_CTRL = 0x6A  # RM §4.29: FIFO_EN 6, FIFO_RESET 2
MPU6050_PWR_MGMT_1 = 0x6B  # RM §4.30: DEVICE_RESET 7, SLEEP 6, CLKSEL [2:0]; reset 0x40
MPU6050_FIFO_COUNTH = 0x72  # RM §4.32: 16-bit byte count, high byte first
MPU6050_FIFO_R_W = 0x74  # RM §4.33
MPU6050_WHO_AM_I = 0x75  # RM §4.34: 0x68 (AD0 pin not reflected)

MPU6050 = ChipSpec(
    part="MPU-6050",
    vendor="InvenSense",
    datasheet="PS-MPU-6000A-00 Rev 3.4; RM-MPU-6000A-00 Rev 4.2",
    addresses=(0x68, 0x69),  # PS §6.4 / RM §4.34: b110100X, X = AD0
    whoami_reg=MPU6050_WHO_AM_I,
    whoami=0x68,
    max_i2c_hz=400_000,  # PS §1/§6.4: "400kHz Fast Mode I2C"
    # RM §3: all registers reset to 0x00 except PWR_MGMT_1 (0x40) and WHO_AM_I (0x68)
    reset_values={MPU6050_SMPLRT_DIV: 0x00, MPU6050_CONFIG: 0x00, MPU6050_GYRO_CONFIG: 0x00,
                  MPU6050_FIFO_EN: 0x00, MPU6050_INT_STATUS: 0x00, MPU6050_USER_CTRL: 0x00,
                  MPU6050_PWR_MGMT_1: 0x40, MPU6050_WHO_AM_I: 0x68},
    gyro_reg=MPU6050_GYRO_XOUT_H,
    byteorder=">",
    range_bits=Bits(MPU6050_GYRO_CONFIG, 3, 2),
    # PS §6.1 table "Gyroscope sensitivity", RM §4.19: 131, 65.5, 32.8, 16.4 LSB/(°/s)
    ranges=(Range(250, 0, 131.0), Range(500, 1, 65.5), Range(1000, 2, 32.8), Range(2000, 3, 16.4)),
    odr_bits=None,
    odrs=(),
    lpf_bits=Bits(MPU6050_CONFIG, 0, 3),
    # RM §4.3 DLPF_CFG table (gyroscope bandwidth, delay, Fs); the filter structure is
    # not published: modelled as a first-order low-pass at the bandwidth (docs/chips.md)
    lpfs=(Lpf(0, bw_hz=256, base_hz=8000, delay_ms=0.98), Lpf(1, bw_hz=188, base_hz=1000, delay_ms=1.9),
          Lpf(2, bw_hz=98, base_hz=1000, delay_ms=2.8), Lpf(3, bw_hz=42, base_hz=1000, delay_ms=4.8),
          Lpf(4, bw_hz=20, base_hz=1000, delay_ms=8.3), Lpf(5, bw_hz=10, base_hz=1000, delay_ms=13.4),
          Lpf(6, bw_hz=5, base_hz=1000, delay_ms=18.6), Lpf(7, bw_hz=None, base_hz=8000)),  # 7: reserved
    lpf_default=0,  # RM §3: CONFIG resets to 0x00
    divider_bits=Bits(MPU6050_SMPLRT_DIV, 0, 8),
    drdy=(MPU6050_INT_STATUS, 0x01),
    drdy_clear_on_read=True,
    overrun=None,
    # RM §4.30 DEVICE_RESET; PS §? start-up: 100 ms allowed after reset
    reset=(Write(MPU6050_PWR_MGMT_1, 0x80, 100_000_000),),
    # wake, clock = PLL with X gyro reference (RM §4.30 CLKSEL = 1)
    power_on=(Write(MPU6050_PWR_MGMT_1, 0x01, 0),),
    config_regs=(MPU6050_SMPLRT_DIV, MPU6050_CONFIG, MPU6050_GYRO_CONFIG),
    run_when=((Bits(MPU6050_PWR_MGMT_1, 6, 1), 0),),  # SLEEP = 0
    start_delay_ns=30_000_000,  # PS §6.1 gyro start-up time 30 ms (DLPF on)
    fifo=Fifo(
        count_reg=MPU6050_FIFO_COUNTH, count_len=2, count_order=">", count_mask=0xFFFF,
        count_unit="bytes",
        data_reg=MPU6050_FIFO_R_W,
        frame=6, gyro_at=0,  # RM §4.33: registers 0x43..0x48 in register order
        capacity=1024,  # PS §7.17: 1024-byte FIFO
        overflow=(MPU6050_INT_STATUS, 0x10), overflow_clear_on_read=True,
        # RM §4.33: "When the FIFO buffer has overflowed, the oldest data will be
        # lost and new data will be written to the FIFO."  Bytes, not frames.
        on_full="drop_oldest", byte_granular=True,
        enable=(Write(MPU6050_USER_CTRL, 0x04), Write(MPU6050_FIFO_EN, 0x70),
                Write(MPU6050_USER_CTRL, 0x40)),
        flush=(Write(MPU6050_USER_CTRL, 0x44),),
        active_when=((Bits(MPU6050_USER_CTRL, 6, 1), 1), (Bits(MPU6050_FIFO_EN, 4, 3), 0b111)),
        mode_bits=None, modes={},
        flush_bits=Bits(MPU6050_USER_CTRL, 2, 1),
        # RM §4.33: an empty FIFO returns the last byte read again
        empty_byte=None,
    ),
)


# ======================================================================= ICM-42688-P
# TDK InvenSense DS-000347 Rev 1.7, §14 (user bank 0 register map) and §6 (FIFO);
# register addresses and bit positions also match Linux
# drivers/iio/imu/inv_icm42600/inv_icm42600.h.
ICM42688_DEVICE_CONFIG = 0x11  # §14.1: SOFT_RESET_CONFIG bit 0 (wait 1 ms)
ICM42688_FIFO_CONFIG = 0x16  # §14.3: FIFO_MODE [7:6] 00 bypass, 01 stream, 1x stop-on-full
ICM42688_GYRO_DATA_X1 = 0x25  # §14.12..: X1 (high) X0 Y1 Y0 Z1 Z0, big-endian by default
ICM42688_INT_STATUS = 0x2D  # §14.19: DATA_RDY 3, FIFO_THS 2, FIFO_FULL 1; cleared on read
ICM42688_FIFO_COUNTH = 0x2E  # §14.20: byte count, big-endian (INTF_CONFIG0 default)
ICM42688_FIFO_DATA = 0x30  # §14.22
ICM42688_SIGNAL_PATH_RESET = 0x4B  # §14.30: FIFO_FLUSH bit 1
ICM42688_INTF_CONFIG0 = 0x4C  # §14.31: reset 0x30 (count + data big-endian, count in bytes)
ICM42688_PWR_MGMT0 = 0x4E  # §14.33: GYRO_MODE [3:2] 11 = low noise
ICM42688_GYRO_CONFIG0 = 0x4F  # §14.34: GYRO_FS_SEL [7:5], GYRO_ODR [3:0]; reset 0x06
ICM42688_GYRO_ACCEL_CONFIG0 = 0x52  # §14.37: GYRO_UI_FILT_BW [3:0]; reset 0x11
ICM42688_FIFO_CONFIG1 = 0x5F  # §14.41: TEMP_EN 2, GYRO_EN 1, ACCEL_EN 0
ICM42688_FIFO_CONFIG2 = 0x60  # §14.42/43: watermark [11:0], little-endian over 0x60/0x61
ICM42688_FIFO_LOST_PKT0 = 0x6C  # §14.48: lost packets, little-endian 16-bit
ICM42688_WHO_AM_I = 0x75  # §14.53: 0x47

ICM42688P = ChipSpec(
    part="ICM-42688-P",
    vendor="TDK InvenSense",
    datasheet="DS-000347 Rev 1.7",
    addresses=(0x68, 0x69),  # §9.3: b110100X, X = AP_AD0
    whoami_reg=ICM42688_WHO_AM_I,
    whoami=0x47,
    max_i2c_hz=1_000_000,  # I2C timing table: Fast-mode Plus, f_SCL up to 1 MHz (section UNCONFIRMED)
    reset_values={ICM42688_DEVICE_CONFIG: 0x00, ICM42688_FIFO_CONFIG: 0x00,
                  ICM42688_INT_STATUS: 0x10, ICM42688_SIGNAL_PATH_RESET: 0x00,
                  ICM42688_INTF_CONFIG0: 0x30, ICM42688_PWR_MGMT0: 0x00,
                  ICM42688_GYRO_CONFIG0: 0x06, ICM42688_GYRO_ACCEL_CONFIG0: 0x11,
                  ICM42688_FIFO_CONFIG1: 0x00, ICM42688_FIFO_CONFIG2: 0x00,
                  ICM42688_FIFO_CONFIG2 + 1: 0x00, ICM42688_WHO_AM_I: 0x47},
    gyro_reg=ICM42688_GYRO_DATA_X1,
    byteorder=">",
    range_bits=Bits(ICM42688_GYRO_CONFIG0, 5, 3),
    # §3.1 table 1 gyroscope sensitivity scale factor (LSB/(°/s))
    ranges=(Range(2000, 0, 16.4), Range(1000, 1, 32.8), Range(500, 2, 65.5),
            Range(250, 3, 131.0), Range(125, 4, 262.0), Range(62.5, 5, 524.3),
            Range(31.25, 6, 1048.6), Range(15.625, 7, 2097.2)),
    odr_bits=Bits(ICM42688_GYRO_CONFIG0, 0, 4),
    # §14.34 GYRO_ODR codes (the 500 Hz code 1111 follows 12.5 Hz, 1011)
    odrs=(Odr(32000, 0x1), Odr(16000, 0x2), Odr(8000, 0x3), Odr(4000, 0x4), Odr(2000, 0x5),
          Odr(1000, 0x6), Odr(200, 0x7), Odr(100, 0x8), Odr(50, 0x9), Odr(25, 0xA),
          Odr(12.5, 0xB), Odr(500, 0xF)),
    lpf_bits=Bits(ICM42688_GYRO_ACCEL_CONFIG0, 0, 4),
    # §14.37 GYRO_UI_FILT_BW (low-noise mode): 0 ODR/2, 1 max(400 Hz, ODR)/4 (default),
    # 2 /5, 3 /8, 4 /10, 5 /16, 6 /20, 7 /40; 14/15 low-latency (bandwidth not listed)
    lpfs=(Lpf(0, divisor=2), Lpf(1, divisor=4, floor_hz=400), Lpf(2, divisor=5, floor_hz=400),
          Lpf(3, divisor=8, floor_hz=400), Lpf(4, divisor=10, floor_hz=400),
          Lpf(5, divisor=16, floor_hz=400), Lpf(6, divisor=20, floor_hz=400),
          Lpf(7, divisor=40, floor_hz=400), Lpf(14), Lpf(15)),
    # §14.36 GYRO_CONFIG1 GYRO_UI_FILT_ORD resets to 01 = 2nd order (the driver keeps it)
    lpf_order=2,
    lpf_default=1,  # GYRO_ACCEL_CONFIG0 resets to 0x11
    divider_bits=None,
    drdy=(ICM42688_INT_STATUS, 0x08),
    drdy_clear_on_read=True,
    overrun=None,
    reset=(Write(ICM42688_DEVICE_CONFIG, 0x01, 1_000_000),),  # §14.1: wait 1 ms
    # gyro in low-noise mode, accel off; §12.9: no register write for 200 µs after
    power_on=(Write(ICM42688_PWR_MGMT0, 0x0C, 200_000),),
    config_regs=(ICM42688_GYRO_CONFIG0, ICM42688_GYRO_ACCEL_CONFIG0),
    run_when=((Bits(ICM42688_PWR_MGMT0, 2, 2), 0b11),),  # GYRO_MODE = low noise
    start_delay_ns=45_000_000,  # §14.33 note: gyro kept on ≥ 45 ms (Linux waits 60 ms)
    fifo=Fifo(
        # INT_STATUS, FIFO_COUNTH, FIFO_COUNTL are adjacent: one 3-byte read
        count_reg=ICM42688_FIFO_COUNTH, count_len=2, count_order=">", count_mask=0xFFFF,
        count_unit="bytes",
        data_reg=ICM42688_FIFO_DATA,
        # §6.1 packet 2 (gyro only, 8 bytes): header, GX1 GX0 GY1 GY0 GZ1 GZ0, temp (1 byte)
        frame=8, gyro_at=1,
        # header: HEADER_MSG 7 (1 = empty), HEADER_ACCEL 6, HEADER_GYRO 5
        tag_at=0, tag_mask=0xE0, tag_value=0x20,
        frame_fill=((0, 0x20), (7, 0x00)),
        capacity=2048,  # §6.1: 2 kB FIFO
        overflow=(ICM42688_INT_STATUS, 0x02), overflow_clear_on_read=True,
        # UNCONFIRMED: what stream mode does when full; modelled as new packets
        # dropped (and counted in FIFO_LOST_PKT) until space is read free.
        on_full="drop_new",
        enable=(Write(ICM42688_FIFO_CONFIG1, 0x06), Write(ICM42688_SIGNAL_PATH_RESET, 0x02),
                Write(ICM42688_FIFO_CONFIG, 0x40)),
        flush=(Write(ICM42688_SIGNAL_PATH_RESET, 0x02),),
        active_when=((Bits(ICM42688_FIFO_CONFIG1, 1, 1), 1),),
        mode_bits=Bits(ICM42688_FIFO_CONFIG, 6, 2),
        modes={0: "bypass", 1: "drop_new", 2: "halt", 3: "halt"},
        flush_bits=Bits(ICM42688_SIGNAL_PATH_RESET, 1, 1),
        watermark=(Bits(ICM42688_FIFO_CONFIG2, 0, 8), Bits(ICM42688_FIFO_CONFIG2 + 1, 0, 4)),
        empty_byte=0xFF,  # FIFO_DATA reset value 0xFF; header bit 7 = "FIFO empty"
        lost_count_reg=ICM42688_FIFO_LOST_PKT0,
    ),
)


# ========================================================================== LSM6DSO
# ST DS12140 Rev 2, §9 register description; FIFO §6.5.  Addresses, codes and
# scales also match Linux drivers/iio/imu/st_lsm6dsx/st_lsm6dsx_core.c (wai 0x6c).
LSM6DSO_FIFO_CTRL1 = 0x07  # §9.2: WTM[7:0]
LSM6DSO_FIFO_CTRL2 = 0x08  # §9.3: WTM8 bit 0
LSM6DSO_FIFO_CTRL3 = 0x09  # §9.4: BDR_GY [7:4] (same codes as ODR_G), BDR_XL [3:0]
LSM6DSO_FIFO_CTRL4 = 0x0A  # §9.5: FIFO_MODE [2:0]: 000 bypass, 001 FIFO, 110 continuous
LSM6DSO_WHO_AM_I = 0x0F  # §9.11: 0x6C
LSM6DSO_CTRL2_G = 0x11  # §9.13: ODR_G [7:4], FS_G [3:2], FS_125 bit 1
LSM6DSO_CTRL3_C = 0x12  # §9.14: BDU 6, IF_INC 2 (reset 1), SW_RESET 0; reset 0x04
LSM6DSO_CTRL4_C = 0x13  # §9.15: LPF1_SEL_G bit 1
LSM6DSO_CTRL6_C = 0x15  # §9.17: FTYPE [2:0] gyro LPF1 bandwidth
LSM6DSO_STATUS_REG = 0x1E  # §9.26: GDA bit 1
LSM6DSO_OUTX_L_G = 0x22  # §9.28-9.30: X_L X_H Y_L Y_H Z_L Z_H, little-endian
LSM6DSO_FIFO_STATUS1 = 0x3A  # §9.42: DIFF_FIFO[7:0] (words)
LSM6DSO_FIFO_STATUS2 = 0x3B  # §9.43: WTM_IA 7, OVR_IA 6, FULL_IA 5, OVR_LATCHED 3, DIFF_FIFO[9:8]
LSM6DSO_FIFO_DATA_OUT_TAG = 0x78  # §9.80: TAG_SENSOR [7:3], TAG_CNT [2:1], parity 0

LSM6DSO = ChipSpec(
    part="LSM6DSO",
    vendor="STMicroelectronics",
    datasheet="DS12140 Rev 2",
    addresses=(0x6A, 0x6B),  # §5.2.1 table: 110101x, x = SDO/SA0
    whoami_reg=LSM6DSO_WHO_AM_I,
    whoami=0x6C,
    max_i2c_hz=1_000_000,  # I2C slave timing table: Fast-mode Plus, 1 MHz (UNCONFIRMED)
    reset_values={LSM6DSO_FIFO_CTRL1: 0x00, LSM6DSO_FIFO_CTRL2: 0x00, LSM6DSO_FIFO_CTRL3: 0x00,
                  LSM6DSO_FIFO_CTRL4: 0x00, LSM6DSO_WHO_AM_I: 0x6C, LSM6DSO_CTRL2_G: 0x00,
                  LSM6DSO_CTRL3_C: 0x04, LSM6DSO_CTRL4_C: 0x00, LSM6DSO_CTRL6_C: 0x00,
                  LSM6DSO_STATUS_REG: 0x00},
    gyro_reg=LSM6DSO_OUTX_L_G,
    byteorder="<",
    # FS_G [3:2] with FS_125 [1] read as one 3-bit field [3:1]
    range_bits=Bits(LSM6DSO_CTRL2_G, 1, 3),
    # §4.1 table 2 G_So: 4.375, 8.75, 17.50, 35, 70 mdps/LSB
    ranges=(Range(125, 0b001, 1000 / 4.375), Range(250, 0b000, 1000 / 8.75),
            Range(500, 0b010, 1000 / 17.5), Range(1000, 0b100, 1000 / 35.0),
            Range(2000, 0b110, 1000 / 70.0)),
    odr_bits=Bits(LSM6DSO_CTRL2_G, 4, 4),
    # §9.13 table 51 ODR_G; nominal 12.5 ... 6667 Hz (§4.1 lists 1666/3332/6664)
    odrs=(Odr(12.5, 0x1), Odr(26, 0x2), Odr(52, 0x3), Odr(104, 0x4), Odr(208, 0x5),
          Odr(416, 0x6), Odr(833, 0x7), Odr(1666, 0x8), Odr(3332, 0x9), Odr(6664, 0xA)),
    lpf_bits=Bits(LSM6DSO_CTRL6_C, 0, 3),
    # §9.17 FTYPE: the LPF1 bandwidth depends on ODR (table 60). UNCONFIRMED: the
    # table's values are not typed in; every code is modelled with the chain's
    # cut-off of about ODR/4 for ODR <= 833 Hz (docs/chips.md)
    lpfs=tuple(Lpf(c, by_odr=tuple((o, o / 4.0) for o in (12.5, 26, 52, 104, 208, 416, 833)))
               for c in range(8)),
    lpf_default=0,
    divider_bits=None,
    drdy=(LSM6DSO_STATUS_REG, 0x02),
    drdy_clear_on_read=False,  # GDA clears when the output registers are read
    overrun=None,
    reset=(Write(LSM6DSO_CTRL3_C, 0x01, 1_000_000),),  # SW_RESET
    power_on=(Write(LSM6DSO_CTRL3_C, 0x44, 0),),  # BDU + IF_INC
    config_regs=(LSM6DSO_CTRL2_G, LSM6DSO_CTRL6_C),
    start_delay_ns=70_000_000,  # UNCONFIRMED: gyro turn-on time (§4.1 "Ton" 70 ms)
    fifo=Fifo(
        count_reg=LSM6DSO_FIFO_STATUS1, count_len=2, count_order="<", count_mask=0x03FF,
        count_unit="frames",
        data_reg=LSM6DSO_FIFO_DATA_OUT_TAG,
        # §6.5.7: word = TAG + 6 data bytes; the address wraps 0x7E -> 0x78
        frame=7, gyro_at=1,
        # §9.80 TAG_SENSOR [7:3] = 0x01: gyroscope NC (TAG_CNT, parity not checked)
        tag_at=0, tag_mask=0xF8, tag_value=0x01 << 3,
        frame_fill=((0, 0x01 << 3),),
        capacity=512,  # 3 kbyte of data = 512 words (Linux max_fifo_size = 512)
        overflow=(LSM6DSO_FIFO_STATUS2, 0x48), overflow_clear_on_read=True,
        # §6.5.3 continuous mode: new samples overwrite the older ones when full
        on_full="drop_oldest",
        # continuous mode (after BDR_GY is set to the ODR code, batch_bits)
        enable=(Write(LSM6DSO_FIFO_CTRL4, 0x00), Write(LSM6DSO_FIFO_CTRL4, 0x06)),
        # §6.5.1: bypass mode empties the FIFO
        flush=(Write(LSM6DSO_FIFO_CTRL4, 0x00), Write(LSM6DSO_FIFO_CTRL4, 0x06)),
        active_when=(),
        batch_bits=Bits(LSM6DSO_FIFO_CTRL3, 4, 4),
        mode_bits=Bits(LSM6DSO_FIFO_CTRL4, 0, 3),
        modes={0: "bypass", 1: "halt", 3: "drop_oldest", 4: "bypass", 6: "drop_oldest",
               7: "bypass"},
        watermark=(Bits(LSM6DSO_FIFO_CTRL1, 0, 8), Bits(LSM6DSO_FIFO_CTRL2, 0, 1)),
        empty_byte=0x00,
    ),
)


# ===================================================================== BMI088 gyro
# Bosch BST-BMI088-DS001 (gyroscope register map §10.2 / §5.5); values also as in
# Bosch's BMI08x sensor API (bmi08x_defs.h).
BMI088G_CHIP_ID = 0x00  # 0x0F
BMI088G_RATE_X_LSB = 0x02  # X_LSB X_MSB Y_LSB Y_MSB Z_LSB Z_MSB, little-endian
BMI088G_INT_STAT_1 = 0x0A  # bit 7 data ready, bit 4 FIFO interrupt
BMI088G_FIFO_STATUS = 0x0E  # bit 7 fifo_overrun, [6:0] fifo_frame_counter
BMI088G_RANGE = 0x0F  # 0x00 ±2000 ... 0x04 ±125
BMI088G_BANDWIDTH = 0x10  # ODR + filter; bit 7 reads 1 (reset 0x80)
BMI088G_LPM1 = 0x11  # 0x00 normal, 0x80 suspend, 0x20 deep suspend
BMI088G_SOFTRESET = 0x14  # write 0xB6
BMI088G_FIFO_CONFIG_0 = 0x3D  # watermark [6:0]
BMI088G_FIFO_CONFIG_1 = 0x3E  # fifo_mode [7:6]: 00 bypass, 01 FIFO, 10 stream; data_select [1:0]
BMI088G_FIFO_DATA = 0x3F

BMI088_GYRO = ChipSpec(
    part="BMI088-gyro",
    vendor="Bosch Sensortec",
    datasheet="BST-BMI088-DS001",
    addresses=(0x68, 0x69),  # §6.2: gyro 0x68 (SDO2 = GND) / 0x69 (SDO2 = VDDIO)
    whoami_reg=BMI088G_CHIP_ID,
    whoami=0x0F,
    max_i2c_hz=400_000,  # I2C standard and fast mode, up to 400 kHz (UNCONFIRMED)
    reset_values={BMI088G_CHIP_ID: 0x0F, BMI088G_INT_STAT_1: 0x00, BMI088G_FIFO_STATUS: 0x00,
                  BMI088G_RANGE: 0x00, BMI088G_BANDWIDTH: 0x80, BMI088G_LPM1: 0x00,
                  BMI088G_FIFO_CONFIG_0: 0x00, BMI088G_FIFO_CONFIG_1: 0x00},
    gyro_reg=BMI088G_RATE_X_LSB,
    byteorder="<",
    range_bits=Bits(BMI088G_RANGE, 0, 3),
    # GYRO_RANGE table: resolution 16.384 ... 262.144 LSB/(°/s)
    ranges=(Range(2000, 0x00, 16.384), Range(1000, 0x01, 32.768), Range(500, 0x02, 65.536),
            Range(250, 0x03, 131.072), Range(125, 0x04, 262.144)),
    odr_bits=Bits(BMI088G_BANDWIDTH, 0, 4),
    # GYRO_BANDWIDTH table: ODR / filter bandwidth
    odrs=(Odr(2000, 0x00, 532), Odr(2000, 0x01, 230), Odr(1000, 0x02, 116), Odr(400, 0x03, 47),
          Odr(200, 0x04, 23), Odr(100, 0x05, 12), Odr(200, 0x06, 64), Odr(100, 0x07, 32)),
    lpf_bits=None,
    lpfs=(),
    divider_bits=None,
    drdy=(BMI088G_INT_STAT_1, 0x80),
    drdy_clear_on_read=False,
    overrun=None,
    reset=(Write(BMI088G_SOFTRESET, 0xB6, 30_000_000),),  # Bosch API waits 30 ms
    power_on=(Write(BMI088G_LPM1, 0x00, 30_000_000),),
    config_regs=(BMI088G_RANGE, BMI088G_BANDWIDTH),
    run_when=((Bits(BMI088G_LPM1, 5, 3), 0),),  # normal mode (not suspend / deep suspend)
    readonly_bits={BMI088G_BANDWIDTH: 0x80},
    start_delay_ns=30_000_000,
    fifo=Fifo(
        count_reg=BMI088G_FIFO_STATUS, count_len=1, count_order="<", count_mask=0x7F,
        count_unit="frames",
        data_reg=BMI088G_FIFO_DATA,  # burst reads stay on 0x3F
        frame=6, gyro_at=0,  # data_select 00: X, Y, Z, LSB first
        capacity=100,  # 100 frames of 6 bytes
        overflow=(BMI088G_FIFO_STATUS, 0x80), overflow_clear_on_read=False,
        on_full="drop_oldest",  # stream mode: sampling continues, oldest discarded
        enable=(Write(BMI088G_FIFO_CONFIG_1, 0x80),),  # stream mode, XYZ
        flush=(Write(BMI088G_FIFO_CONFIG_1, 0x80),),  # any write clears FIFO + overrun
        active_when=(),
        mode_bits=Bits(BMI088G_FIFO_CONFIG_1, 6, 2),
        modes={0: "bypass", 1: "halt", 2: "drop_oldest", 3: "bypass"},
        flush_on_write=BMI088G_FIFO_CONFIG_1,
        watermark=(Bits(BMI088G_FIFO_CONFIG_0, 0, 7),),
        empty_byte=0x80,  # UNCONFIRMED: an empty FIFO reads 0x8000 per axis
    ),
)


# =========================================================================== L3GD20H
# ST DocID023469 Rev 2, §7 register description.  Multi-byte I2C reads
# auto-increment only when bit 7 of the sub-address is set (§5.1.1).
# Decision: the 32-level FIFO is not used (its stream-mode level counter cannot
# tell 32 from 31 samples and the first read after an overrun repeats data,
# AN4506 §5); the driver polls STATUS + OUT registers, which also detects
# overrun (ZYXOR) for the gap report.
L3GD20H_WHO_AM_I = 0x0F  # §7.1: 0xD7
L3GD20H_CTRL1 = 0x20  # §7.2: DR [7:6], BW [5:4], PD 3, Zen 2, Xen 1, Yen 0; reset 0x07
L3GD20H_CTRL4 = 0x23  # §7.5: BDU 7, BLE 6, FS [5:4]
L3GD20H_CTRL5 = 0x24  # §7.6: FIFO_EN 6
L3GD20H_STATUS = 0x27  # §7.9: ZYXOR 7, ZYXDA 3
L3GD20H_OUT_X_L = 0x28  # §7.10-7.15: X_L X_H Y_L Y_H Z_L Z_H, little-endian (BLE = 0)
L3GD20H_FIFO_CTRL = 0x2E  # §7.16 (not used)
L3GD20H_FIFO_SRC = 0x2F  # §7.17 (not used)
L3GD20H_LOW_ODR = 0x39  # §7.26: SW_RES 2, LOW_ODR 0

# Each chip is a ChipSpec declared as data from its datasheet: the declarations
# share their shape (register map, ranges, ODR bits) by design, not by copy.
L3GD20H = ChipSpec(
    part="L3GD20H",
    vendor="STMicroelectronics",
    datasheet="DocID023469 Rev 2",
    addresses=(0x6A, 0x6B),  # §5.1.1 table 19: 110101x, x = SDO/SA0
    whoami_reg=L3GD20H_WHO_AM_I,
    whoami=0xD7,
    max_i2c_hz=400_000,  # I2C slave timing table: Fast mode, 400 kHz (section UNCONFIRMED)
    reset_values={L3GD20H_WHO_AM_I: 0xD7, L3GD20H_CTRL1: 0x07, L3GD20H_CTRL4: 0x00,
                  L3GD20H_CTRL5: 0x00, L3GD20H_STATUS: 0x00, L3GD20H_FIFO_CTRL: 0x00,
                  L3GD20H_LOW_ODR: 0x00},
    gyro_reg=L3GD20H_OUT_X_L,
    byteorder="<",
    range_bits=Bits(L3GD20H_CTRL4, 4, 2),
    # §2.1 table 3 So: 8.75, 17.50, 70 mdps/digit for ±245/±500/±2000 (FS 10 and 11: 2000)
    ranges=(Range(245, 0b00, 1000 / 8.75), Range(500, 0b01, 1000 / 17.5),
            Range(2000, 0b10, 1000 / 70.0)),
    odr_bits=Bits(L3GD20H_CTRL1, 6, 2),
    # §7.2 table 21, LOW_ODR = 0: DR 00 100 Hz, 01 200 Hz, 10 400 Hz, 11 800 Hz
    # (the 12.5/25/50 Hz rates with LOW_ODR = 1 are not offered)
    odrs=(Odr(100, 0b00), Odr(200, 0b01), Odr(400, 0b10), Odr(800, 0b11)),
    lpf_bits=Bits(L3GD20H_CTRL1, 4, 2),
    # §7.2 table 21 "DR and BW configuration setting" (LOW_ODR = 0), cut-off [Hz] per
    # BW code at DR 100/200/400/800 Hz; the filter is modelled as first order
    lpfs=tuple(Lpf(c, by_odr=((100, (12.5, 25, 25, 25)[c]), (200, (12.5, 25, 50, 70)[c]),
                              (400, (20, 25, 50, 110)[c]), (800, (30, 35, 50, 100)[c])))
               for c in range(4)),
    lpf_default=0,
    divider_bits=None,
    drdy=(L3GD20H_STATUS, 0x08),
    drdy_clear_on_read=False,  # ZYXDA clears when the output registers are read
    overrun=(L3GD20H_STATUS, 0x80),
    reset=(Write(L3GD20H_LOW_ODR, 0x04, 1_000_000),),  # SW_RES; UNCONFIRMED settle time
    power_on=(),
    config_regs=(L3GD20H_CTRL1, L3GD20H_CTRL4),
    config_fixed={L3GD20H_CTRL1: 0x0F, L3GD20H_CTRL4: 0x80},  # PD + XYZ enable; BDU
    run_when=((Bits(L3GD20H_CTRL1, 3, 1), 1),),  # PD = 1: normal mode
    autoinc_bit=0x80,
    start_delay_ns=50_000_000,  # UNCONFIRMED turn-on time
    fifo=None,
)


# ========================================================================== TCA9548A


@dataclass(frozen=True)
class MuxSpec(Part):
    """An I2C switch with one control register and no sub-address."""

    channels: int
    reset_value: int
    multi_select: bool  # several channels may be open at once
    max_i2c_hz: int = 400_000  # fastest SCL clock the part supports


# TI SCPS207F: §8.5.2 table 1 address 1110 A2 A1 A0 = 0x70..0x77; §8.5.4 table 2:
# one control byte written/read with no register address; bit n opens channel n,
# several may be open at once; 0x00 (none selected) at power-up / reset.
TCA9548A = MuxSpec(
    part="TCA9548A",
    vendor="Texas Instruments",
    datasheet="SCPS207F",
    addresses=tuple(range(0x70, 0x78)),
    channels=8,
    reset_value=0x00,
    multi_select=True,
    max_i2c_hz=400_000,  # §1: 0- to 400-kHz clock frequency
)


#: Every gyro part by name.
PARTS: dict[str, ChipSpec] = {s.part: s for s in (MPU6050, ICM42688P, LSM6DSO, BMI088_GYRO, L3GD20H)}
#: Every mux part by name.
MUXES: dict[str, MuxSpec] = {TCA9548A.part: TCA9548A}


def part(name: str) -> ChipSpec:
    """The spec of a gyro part by name (case and dashes ignored)."""
    key = name.replace("-", "").replace("_", "").lower()
    for p, spec in PARTS.items():
        if p.replace("-", "").lower() == key:
            return spec
    raise KeyError(f"unknown part {name!r} (known: {', '.join(PARTS)})")


def candidates(address: int) -> list[ChipSpec]:
    """Parts that can sit at ``address``."""
    return [s for s in PARTS.values() if address in s.addresses]
