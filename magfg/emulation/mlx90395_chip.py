"""Command-level emulator of the MLX90395 magnetometer, I²C slave side.

Its protocol model is written here on its own, from the public descriptions of the chip
(Melexis' MLX90395 / MLX90394 material and the open drivers for it; the driver module
lists which parts are assumptions): configuration words at byte 2N, command/status and
measurement frame at 0x80, the commands start burst, start single measurement, exit,
reset (others answer with the ERROR status bit), the status byte (DRDY, RT reported once
after a reset, OVF, ERROR, mode bits), conversion time from OSR / DIG_FILT, int16
outputs at the LSB of the configured GAIN_SEL and RES_XYZ, OVF with the output pinned
at the rail when a field component exceeds ``range_T`` or the int16 span, and the frame
CRC-8 (polynomial x⁸+x⁵+x³+x²+x+1, 0x2F, initial value 0, no final XOR: CRC-8/OPENSAFETY),
computed here by polynomial long division. A stuck data-ready (injected) keeps DRDY low
until the master sends exit (its recovery), when the fault is tallied.
Not emulated: wake-up-on-change, temperature and voltage (read as 0), memory
store/recall, the unique ID.

Physics comes from ``truth(t) -> (field_sensor_T, specific_force_sensor_mps2,
angular_rate_sensor_radps)``, sampled at the end of each conversion on ``clock``.
"""

import time

import numpy as np

from magfg.core.rig import load_rig
from magfg.emulation.bus import COMMAND_ERROR, CRC, SATURATION, DataReadyGate, FaultInjector

CHIP = "MLX90395"
DEFAULT_ADDRESS = 0x0C
MEMORY_BYTES = 0x80
COMMAND_REGISTER = 0x80  # write [0x80, command]; reads from 0x80 return status, CRC, X, Y, Z, T, V
CMD_START_BURST, CMD_SINGLE_MEASUREMENT, CMD_EXIT, CMD_RESET, CMD_NOP = 0x10, 0x30, 0x80, 0xF0, 0x00
STATUS_DRDY, STATUS_RT, STATUS_OVF, STATUS_ERROR = 0x01, 0x02, 0x04, 0x08
STATUS_SM_MODE, STATUS_BURST_MODE = 0x20, 0x80
REG0, REG2 = 0x00, 0x04  # byte addresses of configuration words 0 and 2
REG0_RESET_VALUE, REG2_RESET_VALUE = 0x0080, 0x0000
AXIS_BITS = (0x02, 0x04, 0x08)  # X, Y, Z in the command's axis nibble
DATA_BYTES = 10  # X, Y, Z, T, V
INT16_MIN, INT16_MAX = -(2**15), 2**15 - 1
CRC_GENERATOR = 0x12F  # x⁸ + x⁵ + x³ + x² + x + 1
# Sensitivity 2.5 µT / 16 per LSB at gain factor 1, doubled per RES step, over the gain factor of GAIN_SEL.
GAIN_FACTORS = {0: 0.2, 1: 0.25, 2: 0.3333, 3: 0.4, 4: 0.5, 5: 0.6, 6: 0.75, 7: 1.0,
                8: 0.1, 9: 0.125, 10: 0.1667, 11: 0.2, 12: 0.25, 13: 0.3, 14: 0.375, 15: 0.5}
UT_PER_LSB_AT_UNIT_GAIN = 0.15625


def gain_sel(reg0):
    return (reg0 >> 4) & 0xF


def lsb_T(gain, res):
    """T per LSB at GAIN_SEL ``gain`` and RES ``res``."""
    return UT_PER_LSB_AT_UNIT_GAIN * 1e-6 * (1 << res) / GAIN_FACTORS[gain]


def conversion_s(reg2, n_axes):
    """Conversion time, s: n_axes · (67 + 64 · 2^OSR · (2 + 2^DIG_FILT)) µs (OSR bits [1:0], DIG_FILT [4:2])."""
    osr, dig_filt = reg2 & 0x3, (reg2 >> 2) & 0x7
    return n_axes * (67 + 64 * (1 << osr) * (2 + (1 << dig_filt))) * 1e-6


def frame_crc(data):
    """CRC-8 of ``data``: the remainder of data · x⁸ divided by the generator, over GF(2)."""
    remainder = int.from_bytes(bytes(data), "big") << 8
    for shift in range(remainder.bit_length() - 9, -1, -1):
        if remainder >> (shift + 8) & 1:
            remainder ^= CRC_GENERATOR << shift
    return remainder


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
            self.gate.end(recovered=True)  # exit during a stuck episode: the master's recovery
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
        elif cmd != CMD_NOP:  # NOP aside, anything else is rejected
            self.error = True

    def _conversion_time(self):
        return conversion_s(self._word(REG2), sum(bool(self.axes & bit) for bit in AXIS_BITS))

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
        gain = gain_sel(self._word(REG0))
        reg2 = self._word(REG2)
        raw = np.zeros(5, dtype=np.int64)  # X, Y, Z, T, V
        overflow = False
        for axis, bit in enumerate(AXIS_BITS):  # RES_X, RES_Y, RES_Z: REG2 bits [6:5], [8:7], [10:9]
            if not self.axes & bit:
                continue
            value = np.round(field[axis] / lsb_T(gain, (reg2 >> (5 + 2 * axis)) & 0b11))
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
        frame = bytearray([status, frame_crc(self.data), *self.data])
        end = offset + length
        if offset == 0:
            if self.error:
                self.faults.record(COMMAND_ERROR)  # the master now sees the error bit
            self.reset_pending = self.error = False
        if end > 2 and offset < len(frame):
            corrupt = self.faults.draw("crc")
            if corrupt:
                index = self.faults.rng.integers(max(offset, 2), min(end, len(frame)))
                frame[index] ^= int(self.faults.rng.integers(1, 256))
                self.faults.record(CRC)
            if status & STATUS_DRDY:
                if not (corrupt or self.saturation_delivered):
                    self.faults.record(SATURATION)
                    self.saturation_delivered = True
                self.data_ready = False
            self.gate.end()
        return bytes(frame[offset:end]).ljust(length, b"\x00")
