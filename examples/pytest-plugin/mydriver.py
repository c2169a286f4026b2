"""A user's own MPU-6050 driver: the code under test, written against the smbus2 API.

Register addresses and scales are from the MPU-6000/6050 Register Map and
Descriptions (RM-MPU-6000A-00 rev 4.2): WHO_AM_I 0x75 reads 0x68 (§4.34),
PWR_MGMT_1 0x6B (§4.30, SLEEP is bit 6), GYRO_CONFIG 0x1B FS_SEL in bits 4:3
(§4.4), GYRO_XOUT_H 0x43.. six big-endian bytes (§4.19), 131 LSB/(°/s) at
±250 °/s (§4.19 table).
"""

from __future__ import annotations

import math

WHO_AM_I, PWR_MGMT_1, GYRO_CONFIG, GYRO_XOUT_H = 0x75, 0x6B, 0x1B, 0x43
MUX_ADDRESS = 0x70  # TCA9548A: one control byte, bit k opens channel k
LSB_PER_DPS = {250: 131.0, 500: 65.5, 1000: 32.8, 2000: 16.4}
FS_SEL = {250: 0, 500: 1, 1000: 2, 2000: 3}


class Mpu6050:
    def __init__(self, bus, address: int = 0x68, *, mux_channel: int | None = None, range_dps: int = 250):
        self.bus, self.address, self.mux_channel, self.range_dps = bus, address, mux_channel, range_dps

    def _select(self) -> None:
        if self.mux_channel is not None:
            self.bus.write_byte(MUX_ADDRESS, 1 << self.mux_channel)

    def who_am_i(self) -> int:
        self._select()
        return self.bus.read_byte_data(self.address, WHO_AM_I)

    def start(self) -> None:
        self._select()
        self.bus.write_byte_data(self.address, PWR_MGMT_1, 0x01)  # awake, PLL on the X gyro
        self.bus.write_byte_data(self.address, GYRO_CONFIG, FS_SEL[self.range_dps] << 3)

    def rate(self) -> tuple[float, float, float]:
        """The three rates in rad/s."""
        self._select()
        raw = self.bus.read_i2c_block_data(self.address, GYRO_XOUT_H, 6)
        scale = math.radians(1.0) / LSB_PER_DPS[self.range_dps]
        out = []
        for i in range(3):
            v = (raw[2 * i] << 8) | raw[2 * i + 1]
            out.append((v - 65536 if v & 0x8000 else v) * scale)
        return tuple(out)
