"""Register-level emulator of the LSM6DS3 (accelerometer + gyroscope), I²C slave side.

Emulated: the 128-byte register file with reset values (WHO_AM_I 0x69, CTRL3_C 0x04,
others 0x00, read-only registers ignoring writes), address auto-increment (IF_INC),
block data update (BDU: an output pair is not refreshed between reading its low and
its high byte), SW_RESET and BOOT (self-clearing; BOOT has no other effect here),
per-sensor sample clocks at the ODR written to CTRL1_XL / CTRL2_G, STATUS_REG
XLDA / GDA (set by a new sample, cleared by reading that sensor's outputs), and
int16 quantization at the configured full scale with saturation at the rails.
Not emulated: BLE, FIFO, interrupts, temperature, embedded functions.

Physics comes from ``truth(t) -> (field_sensor_T, specific_force_sensor_mps2,
angular_rate_sensor_radps)`` evaluated at each sample's time on ``clock``.
"""

import time

import numpy as np

from magfg.drivers.i2c import FAULT_SATURATION
from magfg.drivers.lsm6ds3 import (
    ADDRESSES,
    CHIP,
    CTRL1_XL,
    CTRL2_G,
    CTRL3_BDU,
    CTRL3_BOOT,
    CTRL3_C,
    CTRL3_IF_INC,
    CTRL3_RESET_VALUE,
    CTRL3_SW_RESET,
    INT16_MAX,
    INT16_MIN,
    ODR_HZ,
    OUTX_L_G,
    OUTX_L_XL,
    STATUS_GDA,
    STATUS_REG,
    STATUS_XLDA,
    WHO_AM_I,
    WHO_AM_I_VALUE,
    accel_lsb_mps2,
    gyro_lsb_radps,
)
from magfg.emulation.bus import DataReadyGate, FaultInjector

REGISTER_COUNT = 0x80
READ_ONLY = {WHO_AM_I, STATUS_REG, *range(0x20, 0x2E)}


class _Sensor:
    """One of the two sensors: its sample clock, output registers and data-ready state."""

    def __init__(self, ctrl, out, da_bit, truth_index, lsb):
        self.ctrl, self.out, self.da_bit, self.truth_index, self.lsb = ctrl, out, da_bit, truth_index, lsb
        self.power_down()

    def power_down(self):
        self.started_at = None  # s, when the current ODR was written
        self.index = 0  # samples produced since then
        self.fresh = False  # data-ready
        self.saturated = False  # latest sample has an axis at an int16 rail
        self.saturation_delivered = False
        self.low_read = set()  # output low bytes read while their high byte was not (BDU)

    def owns(self, register):
        return self.out <= register < self.out + 6


class LSM6DS3Chip:
    """LSM6DS3 emulator answering combined I²C transfers (see emulation.bus)."""

    def __init__(self, truth, *, address=0x6A, clock=time.monotonic, faults=None):
        if address not in ADDRESSES:
            raise ValueError(f"{CHIP} address must be 0x6A or 0x6B, got 0x{address:02X}")
        self.address = address
        self.truth = truth
        self.clock = clock
        self.faults = faults if faults is not None else FaultInjector()
        self.gate = DataReadyGate(self.faults)
        self.regs = bytearray(REGISTER_COUNT)
        self.accel = _Sensor(CTRL1_XL, OUTX_L_XL, STATUS_XLDA, 1, accel_lsb_mps2)
        self.gyro = _Sensor(CTRL2_G, OUTX_L_G, STATUS_GDA, 2, gyro_lsb_radps)
        self.pointer = 0
        self._reset()

    def _reset(self):
        self.regs[:] = bytes(REGISTER_COUNT)
        self.regs[WHO_AM_I] = WHO_AM_I_VALUE
        self.regs[CTRL3_C] = CTRL3_RESET_VALUE
        for sensor in (self.accel, self.gyro):
            sensor.power_down()
        self.gate.end()

    def transfer(self, segments):
        self.faults.maybe_nack(CHIP)
        now = self.clock()
        self._advance(now)
        reads, delivered = [], False
        for kind, payload in segments:
            if kind == "w":
                self.pointer = payload[0]
                for value in payload[1:]:
                    self._write(self.pointer, value, now)
                    self._step()
            else:
                data = bytearray()
                for _ in range(payload):
                    value, newly_saturated = self._read(self.pointer, now)
                    data.append(value)
                    delivered |= newly_saturated
                    self._step()
                reads.append(bytes(data))
        if delivered:
            self.faults.record(FAULT_SATURATION)
        return reads

    def _step(self):
        if self.regs[CTRL3_C] & CTRL3_IF_INC:
            self.pointer = (self.pointer + 1) % REGISTER_COUNT

    def _write(self, register, value, now):
        if register in READ_ONLY:
            return
        if register == CTRL3_C:
            if value & CTRL3_SW_RESET:
                self._reset()
                return
            value &= ~CTRL3_BOOT  # reboot is instantaneous here
        for sensor in (self.accel, self.gyro):
            if register == sensor.ctrl and (value >> 4) != (self.regs[register] >> 4):
                sensor.power_down()
                sensor.started_at = now if ODR_HZ.get(value >> 4) else None
        self.regs[register] = value

    def _read(self, register, now):
        """(byte, whether it delivers a saturated sample not yet delivered)."""
        if register == STATUS_REG:
            flags = (STATUS_XLDA if self.accel.fresh else 0) | (STATUS_GDA if self.gyro.fresh else 0)
            return (flags if self.gate.visible(now) else 0), False
        for sensor in (self.accel, self.gyro):
            if sensor.owns(register):
                self.gate.end()
                sensor.fresh = False
                if (register - sensor.out) % 2 == 0:
                    sensor.low_read.add(register)
                else:
                    sensor.low_read.discard(register - 1)
                newly = sensor.saturated and not sensor.saturation_delivered
                sensor.saturation_delivered |= newly
                return self.regs[register], newly
        return self.regs[register], False

    def _advance(self, now):
        """Latch the newest sample of each running sensor (BDU permitting)."""
        for sensor in (self.accel, self.gyro):
            if sensor.started_at is None:
                continue
            odr = ODR_HZ[self.regs[sensor.ctrl] >> 4]
            index = int(np.floor((now - sensor.started_at) * odr))
            held = self.regs[CTRL3_C] & CTRL3_BDU and sensor.low_read
            if index > sensor.index and not held:
                sensor.index = index
                self._latch(sensor, sensor.started_at + index / odr)

    def _latch(self, sensor, t):
        lsb = sensor.lsb(self.regs[sensor.ctrl])
        value = np.array(self.truth(t)[sensor.truth_index], dtype=float)
        if sensor is self.accel and self.faults.draw("saturation"):
            axis = self.faults.rng.integers(3)
            value[axis] = self.faults.rng.choice((-2.0, 2.0)) * (INT16_MAX + 1) * lsb
        raw = np.clip(np.round(value / lsb), INT16_MIN, INT16_MAX).astype("<i2")
        self.regs[sensor.out : sensor.out + 6] = raw.tobytes()
        sensor.fresh = True
        sensor.saturated = bool(np.any((raw == INT16_MIN) | (raw == INT16_MAX)))
        sensor.saturation_delivered = False
        sensor.low_read.clear()
