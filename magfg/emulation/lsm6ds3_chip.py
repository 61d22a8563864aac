"""Register-level emulator of the LSM6DS3 (accelerometer + gyroscope), I²C slave side.

Emulated: the 128-byte register file with reset values (WHO_AM_I 0x69, CTRL3_C 0x04,
others 0x00, read-only registers ignoring writes), address auto-increment (IF_INC),
block data update (BDU: an output pair is not refreshed between reading its low and
its high byte), SW_RESET and BOOT (self-clearing; BOOT has no other effect here),
per-sensor sample clocks at the ODR written to CTRL1_XL / CTRL2_G, STATUS_REG
XLDA / GDA (set by a new sample, cleared by reading that sensor's outputs), and
int16 quantization at the configured full scale with saturation at the rails.
A stuck data-ready (injected) holds XLDA / GDA low until the master reads the outputs
without them (its recovery); the fault is tallied then, and a saturated sample read that
way is not a delivered measurement.
Not emulated: BLE, FIFO, interrupts, temperature, embedded functions.

Physics comes from ``truth(t) -> (field_sensor_T, specific_force_sensor_mps2,
angular_rate_sensor_radps)`` evaluated at each sample's time on ``clock``.
"""

import time

import numpy as np

from magfg.emulation.bus import SATURATION, DataReadyGate, FaultInjector

# Register map, bits and tables of the LSM6DS3 datasheet (DocID026899), written here on their own.
CHIP = "LSM6DS3"
ADDRESSES = (0x6A, 0x6B)  # SA0 low, high
WHO_AM_I, WHO_AM_I_VALUE = 0x0F, 0x69
CTRL1_XL, CTRL2_G, CTRL3_C = 0x10, 0x11, 0x12
STATUS_REG = 0x1E
OUTX_L_G, OUTX_L_XL = 0x22, 0x28  # gyro X, Y, Z then accel X, Y, Z: int16 little-endian
CTRL3_BOOT, CTRL3_BDU, CTRL3_IF_INC, CTRL3_SW_RESET = 0x80, 0x40, 0x04, 0x01
CTRL3_RESET_VALUE = 0x04
STATUS_XLDA, STATUS_GDA = 0x01, 0x02
ODR_HZ = {1: 13.0, 2: 26.0, 3: 52.0, 4: 104.0, 5: 208.0, 6: 416.0, 7: 833.0, 8: 1660.0, 9: 3330.0, 10: 6660.0}
G_MPS2 = 9.80665  # m/s² per g (standard gravity)
MG_PER_LSB = {0b00: 0.061, 0b01: 0.488, 0b10: 0.122, 0b11: 0.244}  # FS_XL: ±2, ±16, ±4, ±8 g
MDPS_PER_LSB = {0b00: 8.75, 0b01: 17.5, 0b10: 35.0, 0b11: 70.0}  # FS_G: 245, 500, 1000, 2000 dps
MDPS_PER_LSB_FS125 = 4.375  # FS_125 (CTRL2_G bit 1) set
INT16_MIN, INT16_MAX = -(2**15), 2**15 - 1


def accel_lsb_mps2(ctrl1_xl):
    """m/s² per LSB at the FS_XL bits [3:2] of CTRL1_XL."""
    return MG_PER_LSB[(ctrl1_xl >> 2) & 3] * 1e-3 * G_MPS2


def gyro_lsb_radps(ctrl2_g):
    """rad/s per LSB at the FS_G bits [3:2] / FS_125 bit 1 of CTRL2_G."""
    mdps = MDPS_PER_LSB_FS125 if ctrl2_g & 0x02 else MDPS_PER_LSB[(ctrl2_g >> 2) & 3]
    return mdps * 1e-3 * np.pi / 180.0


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
        self._recovery = self.gate.waiting and self.gate.stuck  # data read now are not a measurement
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
            self.faults.record(SATURATION)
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
                self.gate.end(recovered=True)  # outputs read during a stuck episode: the master's recovery
                sensor.fresh = False
                if (register - sensor.out) % 2 == 0:
                    sensor.low_read.add(register)
                else:
                    sensor.low_read.discard(register - 1)
                newly = sensor.saturated and not sensor.saturation_delivered
                sensor.saturation_delivered |= sensor.saturated
                return self.regs[register], newly and not self._recovery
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
