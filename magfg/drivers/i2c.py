"""I²C access with bounded retries, a fault account, and the sensor error types.

Transient bus faults — ``OSError`` with errno ENXIO or EREMOTEIO (the address or a
byte was not acknowledged), EIO, or ETIMEDOUT — are retried up to ``retries`` times
with a short, growing backoff; after that a :class:`SensorBusError` names the chip,
address, register and errno. Every failed attempt is counted in a
:class:`FaultCounter` under its errno name, so a live run can print exactly how many
faults of each kind it saw. Other fault kinds the drivers count there: ``crc``,
``stuck_drdy``, ``saturation``, ``command_error``.
"""

import errno
import os
import time
from collections import Counter
from pathlib import Path

import smbus2

RETRYABLE_ERRNOS = frozenset({errno.ENXIO, errno.EREMOTEIO, errno.EIO, errno.ETIMEDOUT})

FAULT_CRC = "crc"
FAULT_STUCK_DRDY = "stuck_drdy"
FAULT_SATURATION = "saturation"
FAULT_COMMAND_ERROR = "command_error"


def errno_kind(code):
    """Fault kind of an errno: its symbolic name, e.g. ``"EREMOTEIO"``."""
    return errno.errorcode.get(code, f"errno{code}")


class SensorError(Exception):
    """A sensor did not deliver a valid reading; names the chip and its address."""

    def __init__(self, chip, address, message):
        super().__init__(f"{chip} at I2C address 0x{address:02X}: {message}")
        self.chip = chip
        self.address = address


class SensorBusError(SensorError):
    """A bus transfer failed (after retries, if the fault was transient)."""

    def __init__(self, chip, address, register, code, attempts):
        reg = "no register" if register is None else f"register 0x{register:02X}"
        super().__init__(
            chip,
            address,
            f"bus transfer at {reg} failed {attempts} time(s): "
            f"{errno_kind(code)} ({os.strerror(code)})",
        )
        self.register = register
        self.errno = code
        self.attempts = attempts


class DataReadyTimeout(SensorError):
    """The data-ready flag did not rise within the bound (stuck data-ready)."""


class FrameError(SensorError):
    """The chip answered, but with content that fails a check (CRC, identity, status)."""


class FaultCounter:
    """Exact count of faults seen, by kind (errno name, or ``crc``, ``stuck_drdy``, ...)."""

    def __init__(self):
        self._counts = Counter()

    def record(self, kind):
        self._counts[kind] += 1

    def __getitem__(self, kind):
        return self._counts[kind]

    def as_dict(self):
        """Counts by kind, kinds with no fault left out."""
        return {kind: n for kind, n in sorted(self._counts.items()) if n}

    @property
    def total(self):
        return sum(self._counts.values())

    def summary(self):
        counts = self.as_dict()
        if not counts:
            return "no faults"
        return ", ".join(f"{n} {kind}" for kind, n in counts.items())


class I2CDevice:
    """One chip on a bus: smbus2 calls with bounded retry and fault counting.

    ``bus`` is anything with the smbus2.SMBus methods used here; ``sleep`` is the
    backoff sleep (seconds). A call is tried at most ``retries + 1`` times.
    """

    def __init__(self, bus, address, chip, *, retries=3, backoff_s=0.001, faults=None, sleep=time.sleep):
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        self.bus = bus
        self.address = address
        self.chip = chip
        self.retries = retries
        self.backoff_s = backoff_s
        self.faults = faults if faults is not None else FaultCounter()
        self._sleep = sleep

    def read_byte(self, register):
        return self._call(register, self.bus.read_byte_data, self.address, register)

    def write_byte(self, register, value):
        self._call(register, self.bus.write_byte_data, self.address, register, value)

    def read_block(self, register, length):
        return bytes(self._call(register, self.bus.read_i2c_block_data, self.address, register, length))

    def write_block(self, register, data):
        self._call(register, self.bus.write_i2c_block_data, self.address, register, list(data))

    def write_read(self, payload, length):
        """Write ``payload`` then read ``length`` bytes in one combined transfer (repeated start)."""

        def transfer():
            write = smbus2.i2c_msg.write(self.address, bytes(payload))
            read = smbus2.i2c_msg.read(self.address, length)
            self.bus.i2c_rdwr(write, read)
            return bytes(read)

        return self._call(payload[0], transfer)

    def _call(self, register, function, *args):
        attempts = 0
        while True:
            attempts += 1
            try:
                return function(*args)
            except OSError as exc:
                if exc.errno is None:
                    raise
                self.faults.record(errno_kind(exc.errno))
                if exc.errno not in RETRYABLE_ERRNOS or attempts > self.retries:
                    raise SensorBusError(self.chip, self.address, register, exc.errno, attempts) from exc
                self._sleep(self.backoff_s * attempts)


def open_bus(number):
    """smbus2.SMBus for ``/dev/i2c-<number>``; a clear error if that device is absent."""
    path = Path(f"/dev/i2c-{number}")
    if not path.exists():
        raise FileNotFoundError(
            f"I2C bus {path} does not exist: enable the I2C interface and load i2c-dev "
            f"(modprobe i2c-dev), or pick another bus number (ls /dev/i2c-*)"
        )
    try:
        return smbus2.SMBus(number)
    except PermissionError as exc:
        raise PermissionError(f"no permission to open {path}: add the user to the 'i2c' group or run as root") from exc
