"""Command-level emulator of the MLX90395 magnetometer, I²C slave side.

It follows the protocol model in :mod:`magfg.drivers.mlx90395` (whose docstring says
which parts come from public drivers and which are assumptions): the memory map
(configuration words at byte 2N, command/status and measurement frame at 0x80),
the commands start burst, start single measurement, exit, reset (others answer with
the ERROR status bit), the status byte (DRDY, RT reported once after a reset, OVF,
ERROR, mode bits), conversion time from OSR / DIG_FILT, int16 outputs at the LSB of
the configured GAIN_SEL and RES_XYZ, OVF with the output pinned at the rail when a
field component exceeds ``range_T`` or the int16 span, and the frame CRC-8.
Not emulated: wake-up-on-change, temperature and voltage (read as 0), memory
store/recall, the unique ID.

Physics comes from ``truth(t) -> (field_sensor_T, specific_force_sensor_mps2,
angular_rate_sensor_radps)``, sampled at the end of each conversion on ``clock``.
"""

import time

import numpy as np

from magfg.drivers.i2c import FAULT_CRC, FAULT_SATURATION
from magfg.drivers.mlx90395 import (
    CHIP,
    CMD_EXIT,
    CMD_RESET,
    CMD_SINGLE_MEASUREMENT,
    CMD_START_BURST,
    COMMAND_REGISTER,
    DEFAULT_ADDRESS,
    DIG_FILT_MASK,
    DIG_FILT_SHIFT,
    GAIN_SEL_MASK,
    GAIN_SEL_SHIFT,
    INT16_MAX,
    INT16_MIN,
    OSR_MASK,
    OSR_SHIFT,
    REG0,
    REG0_RESET_VALUE,
    REG2,
    REG2_RESET_VALUE,
    RES_SHIFTS,
    STATUS_BURST_MODE,
    STATUS_DRDY,
    STATUS_ERROR,
    STATUS_OVF,
    STATUS_RT,
    STATUS_SM_MODE,
    conversion_time_s,
    crc8,
    lsb_tesla,
)
from magfg.emulation.bus import DataReadyGate, FaultInjector
from magfg.core.rig import load_rig

MEMORY_BYTES = 0x80
AXIS_BITS = (0x02, 0x04, 0x08)  # X, Y, Z in the command's axis nibble
DATA_BYTES = 10  # X, Y, Z, T, V


class MLX90395Chip:
    """MLX90395 emulator answering combined I²C transfers (see emulation.bus).

    range_T: the largest field component the ADC converts, T (the rig's
    magnetometer range by default); beyond it the reading overflows.
    """

    def __init__(self, truth, *, address=DEFAULT_ADDRESS, clock=time.monotonic, faults=None, range_T=None):
        self.address = address
        self.truth = truth
        self.clock = clock
        self.faults = faults if faults is not None else FaultInjector()
        self.range_T = load_rig().magnetometer.range if range_T is None else range_T
        self.gate = DataReadyGate(self.faults)
        self.memory = bytearray(MEMORY_BYTES)
        self.pointer = 0
        self._reset()

    def _reset(self):
        self.memory[:] = bytes(MEMORY_BYTES)
        self._set_word(REG0, REG0_RESET_VALUE)
        self._set_word(REG2, REG2_RESET_VALUE)
        self.mode = None  # None (idle), "single" or "burst"
        self.reset_pending = True
        self.error = False
        self._clear_data()

    def _clear_data(self):
        self.data = bytes(DATA_BYTES)
        self.data_ready = False
        self.overflow = False
        self.saturation_delivered = True
        self.gate.end()

    def _word(self, register):
        return int.from_bytes(self.memory[register : register + 2], "big")

    def _set_word(self, register, value):
        self.memory[register : register + 2] = value.to_bytes(2, "big")

    def transfer(self, segments):
        self.faults.maybe_nack(CHIP)
        now = self.clock()
        self._advance(now)
        reads = []
        for kind, payload in segments:
            if kind == "w":
                self.pointer = payload[0]
                if self.pointer == COMMAND_REGISTER and len(payload) > 1:
                    self._command(payload[1], now)
                elif self.pointer < MEMORY_BYTES:
                    for i, value in enumerate(payload[1:]):
                        self.memory[(self.pointer + i) % MEMORY_BYTES] = value
            elif self.pointer >= COMMAND_REGISTER:
                reads.append(self._read_frame(self.pointer - COMMAND_REGISTER, payload, now))
            else:
                reads.append(bytes(self.memory[(self.pointer + i) % MEMORY_BYTES] for i in range(payload)))
        return reads

    # --- commands and measurements -------------------------------------------------

    def _command(self, cmd, now):
        axes = cmd & 0x0F
        if cmd == CMD_EXIT:
            self.mode = None
            self._clear_data()
        elif cmd == CMD_RESET:
            self._reset()
        elif cmd & 0xF0 in (CMD_SINGLE_MEASUREMENT, CMD_START_BURST) and self.mode is None and axes & 0x0E:
            self.mode = "single" if cmd & 0xF0 == CMD_SINGLE_MEASUREMENT else "burst"
            self._clear_data()
            self.axes = axes
            self.started_at = now
            self.conversion_s = self._conversion_time()
            self.conversions = 0
            if self.mode == "single":
                self.gate.start(now)
        elif cmd != 0x00:  # NOP aside, anything else is rejected
            self.error = True

    def _conversion_time(self):
        reg2 = self._word(REG2)
        osr = (reg2 & OSR_MASK) >> OSR_SHIFT
        dig_filt = (reg2 & DIG_FILT_MASK) >> DIG_FILT_SHIFT
        n_axes = sum(bool(self.axes & bit) for bit in AXIS_BITS)
        return conversion_time_s(osr, dig_filt, n_axes)

    def _advance(self, now):
        if self.mode is None:
            return
        done = int(np.floor((now - self.started_at) / self.conversion_s))
        if self.mode == "single":
            done = min(done, 1)
        if done > self.conversions:
            self.conversions = done
            self._convert(self.started_at + done * self.conversion_s)
            if self.mode == "single":
                self.mode = None

    def _convert(self, t):
        field = np.array(self.truth(t)[0], dtype=float)
        if self.faults.draw("saturation"):
            field[self.faults.rng.integers(3)] = self.faults.rng.choice((-2.0, 2.0)) * self.range_T
        gain_sel = (self._word(REG0) & GAIN_SEL_MASK) >> GAIN_SEL_SHIFT
        reg2 = self._word(REG2)
        raw = np.zeros(5, dtype=np.int64)  # X, Y, Z, T, V
        overflow = False
        for axis, (bit, shift) in enumerate(zip(AXIS_BITS, RES_SHIFTS)):
            if not self.axes & bit:
                continue
            value = np.round(field[axis] / lsb_tesla(gain_sel, (reg2 >> shift) & 0b11))
            if abs(field[axis]) > self.range_T or not INT16_MIN <= value <= INT16_MAX:
                overflow = True
                value = INT16_MAX if field[axis] > 0 else INT16_MIN
            raw[axis] = value
        self.data = raw.astype(">i2").tobytes()
        self.data_ready = True
        self.overflow = overflow
        self.saturation_delivered = not (overflow or np.any((raw[:3] == INT16_MIN) | (raw[:3] == INT16_MAX)))

    # --- reads ---------------------------------------------------------------------

    def _status(self, now):
        status = STATUS_RT if self.reset_pending else 0
        status |= STATUS_ERROR if self.error else 0
        status |= {"single": STATUS_SM_MODE, "burst": STATUS_BURST_MODE}.get(self.mode, 0)
        if self.data_ready:
            status |= STATUS_OVF if self.overflow else 0
            status |= STATUS_DRDY if self.gate.visible(now) else 0
        return status

    def _read_frame(self, offset, length, now):
        status = self._status(now)
        frame = bytearray([status, crc8(self.data), *self.data])
        end = offset + length
        if offset == 0:
            self.reset_pending = self.error = False
        if end > 2 and offset < len(frame):
            corrupt = self.faults.draw("crc")
            if corrupt:
                index = self.faults.rng.integers(max(offset, 2), min(end, len(frame)))
                frame[index] ^= int(self.faults.rng.integers(1, 256))
                self.faults.record(FAULT_CRC)
            if status & STATUS_DRDY:
                if not (corrupt or self.saturation_delivered):
                    self.faults.record(FAULT_SATURATION)
                    self.saturation_delivered = True
                self.data_ready = False
            self.gate.end()
        return bytes(frame[offset:end]).ljust(length, b"\x00")
