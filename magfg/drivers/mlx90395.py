"""Driver for the Melexis MLX90395 3-axis Hall magnetometer over I²C.

The Melexis datasheet could not be consulted; every value below comes from public
drivers for this chip (Adafruit_MLX90395 and CircuitPython adafruit_mlx90395, and
forks of them), or is an assumption, as marked.

From the public drivers:
- default I²C address 0x0C; memory-mapped I²C: configuration word N (16 bit, MSB first)
  at byte address 2N; byte 0x80 is the command/status register: writing [0x80, cmd]
  executes a command and the next read returns the status byte; reading from 0x80
  returns the frame status, CRC, X, Y, Z, T, V (big-endian 16-bit words, 12 bytes).
- commands: start burst 0x10|axes, start single measurement 0x30|axes, exit 0x80,
  reset 0xF0; axis bits T 0x01, X 0x02, Y 0x04, Z 0x08. (On SPI, read measurement
  0x40 and read/write register 0x50/0x60 are commands; on I²C they are the memory
  reads/writes above.)
- status bits: DRDY 0x01, RT (reset happened) 0x02, OVF (ADC overflow) 0x04,
  ERROR (command/communication error) 0x08, SM mode 0x20, WOC mode 0x40, burst
  mode 0x80 (the fork that names 0x80 calls it continuous mode; bit 4 treated as
  reserved because sources disagree on it).
- REG0 (byte 0x00): GAIN_SEL[7:4]; REG2 (byte 0x04): OSR[1:0], DIG_FILT[4:2],
  RES_X[6:5], RES_Y[8:7], RES_Z[10:9]; outputs are two's-complement int16.
- gain factors per GAIN_SEL 0..15 (Adafruit gainMultipliers): 0.2 0.25 0.3333 0.4 0.5
  0.6 0.75 1 0.1 0.125 0.1667 0.2 0.25 0.3 0.375 0.5.

Assumptions (to be checked against the datasheet):
- sensitivity LSB = 0.15625 µT · 2^RES / factor[GAIN_SEL]: the structure and base
  (2.5 µT / 16) of the 16×4 table in one public fork, which gives 2.5 µT/LSB (2.4992
  printed) at GAIN_SEL 4, RES 3, the default here and the rig's value;
- conversion time per axis 67 µs + 64 µs · 2^OSR · (2 + 2^DIG_FILT), as for the
  sibling MLX90393 (used by the emulator; the driver only bounds its wait);
- frame CRC: CRC-8, polynomial 0x2F, initial value 0x00, MSB first, no final XOR,
  over the 10 data bytes X..V (byte 1 of the frame holds it): the catalogue's
  CRC-8/OPENSAFETY (check value 0x3E over "123456789"), as in Melexis' MLX90394 driver;
- DRDY clears when the data are read; reset needs 2 ms before the next command;
  register reset values REG0 0x0080 (GAIN_SEL 8) and REG2 0x0000.
"""

import time
from dataclasses import dataclass

import numpy as np

from magfg.drivers.i2c import (
    FAULT_COMMAND_ERROR,
    FAULT_CRC,
    FAULT_SATURATION,
    FAULT_STUCK_DRDY,
    DataReadyTimeout,
    FrameError,
    I2CDevice,
)

CHIP = "MLX90395"
DEFAULT_ADDRESS = 0x0C
COMMAND_REGISTER = 0x80
CMD_START_BURST = 0x10
CMD_SINGLE_MEASUREMENT = 0x30
CMD_EXIT = 0x80
CMD_RESET = 0xF0
AXES_XYZ = 0x0E

STATUS_DRDY = 0x01
STATUS_RT = 0x02
STATUS_OVF = 0x04
STATUS_ERROR = 0x08
STATUS_SM_MODE = 0x20
STATUS_WOC_MODE = 0x40
STATUS_BURST_MODE = 0x80

REG0 = 0x00  # byte address of configuration word 0
REG2 = 0x04  # byte address of configuration word 2
REG0_RESET_VALUE = 0x0080
REG2_RESET_VALUE = 0x0000
GAIN_SEL_SHIFT, GAIN_SEL_MASK = 4, 0x00F0
OSR_SHIFT, OSR_MASK = 0, 0x0003
DIG_FILT_SHIFT, DIG_FILT_MASK = 2, 0x001C
RES_SHIFTS = (5, 7, 9)  # RES_X, RES_Y, RES_Z, two bits each
RES_MASK = 0x07E0

FRAME_BYTES = 12  # status, CRC, X, Y, Z, T, V
CRC_POLYNOMIAL = 0x2F
GAIN_FACTOR = (0.2, 0.25, 0.3333, 0.4, 0.5, 0.6, 0.75, 1.0, 0.1, 0.125, 0.1667, 0.2, 0.25, 0.3, 0.375, 0.5)
BASE_LSB_T = 2.5e-6 / 16  # T per LSB at GAIN_SEL 7 (factor 1), RES 0
RESET_WAIT_S = 0.002
INT16_MIN, INT16_MAX = -32768, 32767


def lsb_tesla(gain_sel, resolution):
    """Sensitivity, T per LSB, for GAIN_SEL 0..15 and RES_XYZ 0..3 (assumed table)."""
    return BASE_LSB_T * 2**resolution / GAIN_FACTOR[gain_sel]


def conversion_time_s(osr, dig_filt, n_axes=3):
    """Time of one measurement of ``n_axes`` field axes, s (assumed MLX90393 formula)."""
    return n_axes * (67 + 64 * 2**osr * (2 + 2**dig_filt)) * 1e-6


def crc8(data):
    """CRC-8 (polynomial 0x2F, init 0x00, MSB first) of ``data`` bytes."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ CRC_POLYNOMIAL) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def reg2_value(osr, dig_filt, resolution, current=REG2_RESET_VALUE):
    """REG2 with OSR, DIG_FILT and RES_X = RES_Y = RES_Z set, other bits of ``current`` kept."""
    value = current & ~(OSR_MASK | DIG_FILT_MASK | RES_MASK)
    value |= osr << OSR_SHIFT | dig_filt << DIG_FILT_SHIFT
    for shift in RES_SHIFTS:
        value |= resolution << shift
    return value


@dataclass(frozen=True)
class Status:
    """The MLX90395 status byte, decoded."""

    byte: int

    drdy = property(lambda self: bool(self.byte & STATUS_DRDY))
    reset = property(lambda self: bool(self.byte & STATUS_RT))
    overflow = property(lambda self: bool(self.byte & STATUS_OVF))
    error = property(lambda self: bool(self.byte & STATUS_ERROR))
    single_mode = property(lambda self: bool(self.byte & STATUS_SM_MODE))
    woc_mode = property(lambda self: bool(self.byte & STATUS_WOC_MODE))
    burst_mode = property(lambda self: bool(self.byte & STATUS_BURST_MODE))


@dataclass(frozen=True)
class MagSample:
    """One MLX90395 reading: field_T (3,) in T, sensor frame (chip axes).

    raw: the int16 outputs. saturated: the ADC overflowed (status OVF) or an output
    sits at an int16 rail; the value then bounds the field rather than measuring it.
    """

    t: float  # s, driver clock when the frame was read
    field_T: np.ndarray
    raw: np.ndarray
    status: Status
    saturated: bool


class MLX90395:
    """MLX90395 in single-measurement (default) or burst mode, XYZ axes.

    Construction exits any mode, resets, and writes GAIN_SEL, OSR, DIG_FILT, RES_XYZ
    (read-modify-write, read back). :meth:`read` waits for DRDY at most
    ``drdy_timeout_s``, checks the frame CRC (re-measuring up to ``crc_retries`` times)
    and converts to tesla.
    """

    def __init__(
        self,
        bus,
        address=DEFAULT_ADDRESS,
        *,
        gain_sel=4,
        resolution=3,
        osr=1,
        dig_filt=4,
        burst=False,
        retries=3,
        crc_retries=2,
        drdy_timeout_s=0.1,
        poll_s=0.0005,
        faults=None,
        clock=time.monotonic,
        sleep=time.sleep,
    ):
        for name, value, top in (("gain_sel", gain_sel, 15), ("resolution", resolution, 3), ("osr", osr, 3), ("dig_filt", dig_filt, 7)):
            if not 0 <= value <= top:
                raise ValueError(f"{CHIP} {name} must be 0..{top}, got {value}")
        if conversion_time_s(osr, dig_filt) >= drdy_timeout_s:
            raise ValueError(
                f"{CHIP} conversion takes {conversion_time_s(osr, dig_filt):.4f} s at OSR {osr}, DIG_FILT {dig_filt}: "
                f"raise drdy_timeout_s ({drdy_timeout_s} s) or lower them"
            )
        self.gain_sel, self.resolution, self.osr, self.dig_filt = gain_sel, resolution, osr, dig_filt
        self.burst = burst
        self.crc_retries = crc_retries
        self.drdy_timeout_s = drdy_timeout_s
        self.poll_s = poll_s
        self.device = I2CDevice(bus, address, CHIP, retries=retries, faults=faults, sleep=sleep)
        self.faults = self.device.faults
        self._clock = clock
        self._sleep = sleep
        self._rearm = False  # burst mode to start again after a stuck data-ready recovery
        self.init()

    @property
    def lsb_T(self):
        return lsb_tesla(self.gain_sel, self.resolution)

    def _fail(self, message):
        return FrameError(CHIP, self.device.address, message)

    def command(self, cmd):
        """Execute ``cmd``; its :class:`Status`. A status with ERROR set raises."""
        status = Status(self.device.write_read([COMMAND_REGISTER, cmd], 1)[0])
        if status.error:
            self.faults.record(FAULT_COMMAND_ERROR)
            raise self._fail(f"command 0x{cmd:02X} rejected (status 0x{status.byte:02X})")
        return status

    def _read_word(self, register):
        return int.from_bytes(self.device.read_block(register, 2), "big")

    def _write_word(self, register, value):
        self.device.write_block(register, value.to_bytes(2, "big"))
        if (back := self._read_word(register)) != value:
            raise self._fail(f"register 0x{register:02X} reads back 0x{back:04X} after writing 0x{value:04X}")

    def init(self):
        """Exit, reset, configure; then start burst mode if asked."""
        self.device.write_read([COMMAND_REGISTER, CMD_EXIT], 1)
        status = self.command(CMD_RESET)
        if not status.reset:
            raise self._fail(f"no reset acknowledge (status 0x{status.byte:02X}): is this an MLX90395?")
        self._sleep(RESET_WAIT_S)
        reg0 = self._read_word(REG0)
        self._write_word(REG0, reg0 & ~GAIN_SEL_MASK | self.gain_sel << GAIN_SEL_SHIFT)
        self._write_word(REG2, reg2_value(self.osr, self.dig_filt, self.resolution, self._read_word(REG2)))
        if self.burst:
            self.command(CMD_START_BURST | AXES_XYZ)

    def _wait_drdy(self):
        """Wait for DRDY; stuck when a status poll begun after the bound still shows it low.

        Recovery: exit (aborts the measurement; burst mode is started again before the
        next read). The fault is counted once the exit went through, then raised; an exit
        that fails raises the bus error instead.
        """
        deadline = self._clock() + self.drdy_timeout_s
        while True:
            late = self._clock() > deadline
            if Status(self.device.write_read([COMMAND_REGISTER], 1)[0]).drdy:
                return
            if late:
                self.device.write_read([COMMAND_REGISTER, CMD_EXIT], 1)
                self.faults.record(FAULT_STUCK_DRDY)
                self._rearm = self.burst
                raise DataReadyTimeout(
                    CHIP, self.device.address, f"DRDY not set within {self.drdy_timeout_s} s (stuck data-ready)"
                )
            self._sleep(self.poll_s)

    def read(self):
        """The next measurement (:class:`MagSample`)."""
        if self._rearm:
            self.command(CMD_START_BURST | AXES_XYZ)
            self._rearm = False
        for _ in range(self.crc_retries + 1):
            if not self.burst:
                self.command(CMD_SINGLE_MEASUREMENT | AXES_XYZ)
            self._wait_drdy()
            t = self._clock()
            frame = self.device.write_read([COMMAND_REGISTER], FRAME_BYTES)
            if crc8(frame[2:]) == frame[1]:
                return self._sample(t, frame)
            self.faults.record(FAULT_CRC)
        raise self._fail(f"frame CRC wrong {self.crc_retries + 1} times in a row")

    def _sample(self, t, frame):
        status = Status(frame[0])
        if status.error:
            self.faults.record(FAULT_COMMAND_ERROR)
            raise self._fail(f"measurement frame reports an error (status 0x{status.byte:02X})")
        raw = np.frombuffer(frame[2:8], dtype=">i2").astype(np.int64)
        saturated = status.overflow or bool(np.any((raw == INT16_MIN) | (raw == INT16_MAX)))
        if saturated:
            self.faults.record(FAULT_SATURATION)
        return MagSample(t=t, field_T=raw * self.lsb_T, raw=raw, status=status, saturated=saturated)

    def exit(self):
        """Leave burst/single mode (EX command)."""
        self.command(CMD_EXIT)
        self.burst = False
