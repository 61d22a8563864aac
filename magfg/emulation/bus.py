"""An emulated I²C bus, and the fault injection and clock the chip emulators share.

:class:`EmulatedBus` answers the smbus2.SMBus calls the drivers use and routes them
by 7-bit address to chip emulators (an absent address fails with OSError ENXIO, as
the kernel reports a NACKed address). Each chip sees a call as one combined I²C
transfer: a list of segments ``("w", bytes)`` / ``("r", n)``, executed by
``chip.transfer(segments) -> list[bytes]`` (one entry per read segment).

:class:`FaultInjector` draws faults from a seeded numpy Generator and keeps the
exact tally of the faults it delivered, by the kinds the drivers count
(errno name, ``crc``, ``stuck_drdy``, ``saturation``, ``command_error``). The emulation imports nothing
from ``magfg.drivers``: its register maps, CRC, LSBs, timing and fault names are written
here from the datasheets, so that the emulators check the drivers independently.
"""

import errno
import os
from collections import Counter
from ctypes import memmove
from dataclasses import dataclass

import numpy as np
from smbus2.smbus2 import I2C_M_RD

SMBUS_BLOCK_MAX = 32  # bytes, smbus2.I2C_SMBUS_BLOCK_MAX

# Fault kinds of the tally: an errno's symbolic name for a NACK, else one of these.
STUCK_DRDY = "stuck_drdy"
CRC = "crc"
SATURATION = "saturation"
COMMAND_ERROR = "command_error"  # a status with the error bit delivered (e.g. a command while measuring)


def errno_name(code):
    """Symbolic name of an errno, e.g. ``"EREMOTEIO"``."""
    return errno.errorcode.get(code, f"errno{code}")


class SimClock:
    """A settable clock, s: ``clock()`` reads it, ``clock.sleep(dt)`` advances it."""

    def __init__(self, t0=0.0):
        self.t = float(t0)

    def __call__(self):
        return self.t

    def sleep(self, dt):
        self.t += max(float(dt), 0.0)


@dataclass(frozen=True)
class FaultRates:
    """Probability of each fault: per transfer (nack), frame read (crc), wait for
    data-ready (stuck), or measurement (saturation)."""

    nack: float = 0.0
    crc: float = 0.0
    stuck: float = 0.0
    saturation: float = 0.0


class FaultInjector:
    """Seeded fault draws and the tally of faults delivered to the bus master.

    nack_errnos: the errnos a NACKed transfer raises, drawn uniformly.
    """

    def __init__(self, rates=FaultRates(), seed=None, *, nack_errnos=(errno.EREMOTEIO, errno.ENXIO)):
        self.rates = rates
        self.rng = np.random.default_rng(seed)
        self.nack_errnos = tuple(nack_errnos)
        self.tally = Counter()

    def draw(self, kind):
        """True with the probability of ``kind`` (a FaultRates field)."""
        rate = getattr(self.rates, kind)
        return rate > 0 and self.rng.random() < rate

    def record(self, kind):
        self.tally[kind] += 1

    def maybe_nack(self, chip):
        """Raise OSError (NACK) with the nack rate; the transfer then has no effect."""
        if self.draw("nack"):
            code = self.nack_errnos[self.rng.integers(len(self.nack_errnos))]
            self.record(errno_name(code))
            raise OSError(code, f"{os.strerror(code)} (injected NACK from {chip})")


class DataReadyGate:
    """Hides a chip's data-ready flag during injected stuck episodes.

    A wait for data-ready starts with :meth:`start` (first status poll after data were
    read, or a measurement command); each wait is stuck with the injector's stuck rate.
    A stuck data-ready stays low until the bus master gives up and recovers (the chip
    calls :meth:`end` with ``recovered=True``: the LSM6DS3's outputs read without
    data-ready, the MLX90395's exit command). Only then is the fault tallied: a stuck
    episode counts once the master has waited it out, never when it merely began, so
    the tally does not depend on how long the master waited or what the clock did.
    """

    def __init__(self, faults):
        self.faults = faults
        self.waiting = False
        self.stuck = False

    def start(self, now):
        self.waiting = True
        self.stuck = self.faults.draw("stuck")

    def visible(self, now):
        """Whether data-ready may show now; starts a wait if none is open."""
        if not self.waiting:
            self.start(now)
        return not self.stuck

    def end(self, recovered=False):
        """The wait is over; a stuck one ended by the master's recovery is tallied."""
        if self.waiting and self.stuck and recovered:
            self.faults.record(STUCK_DRDY)
        self.waiting = self.stuck = False


@dataclass(frozen=True)
class BusCall:
    """One smbus2 call on the emulated bus.

    register: the register byte of *_data calls (None for i2c_rdwr). data: bytes
    written (write calls), bytes returned (read calls), or for i2c_rdwr a tuple of
    ("w", bytes written) / ("r", bytes read). error: errno name if the call failed.
    """

    address: int
    method: str
    register: int | None
    data: object
    error: str | None = None


class EmulatedBus:
    """smbus2.SMBus stand-in: routes calls by address to chip emulators; logs them."""

    def __init__(self, *chips):
        self.chips = {}
        for chip in chips:
            if chip.address in self.chips:
                raise ValueError(f"two emulated chips at I2C address 0x{chip.address:02X}")
            self.chips[chip.address] = chip
        self.log = []

    def _transfer(self, address, method, register, segments):
        chip = self.chips.get(address)
        try:
            if chip is None:
                raise OSError(errno.ENXIO, f"{os.strerror(errno.ENXIO)} (nothing at I2C address 0x{address:02X})")
            reads = chip.transfer(segments)
        except OSError as exc:
            self.log.append(BusCall(address, method, register, None, errno_name(exc.errno)))
            raise
        return reads

    def read_byte_data(self, i2c_addr, register, force=None):
        (data,) = self._transfer(i2c_addr, "read_byte_data", register, [("w", bytes([register])), ("r", 1)])
        self.log.append(BusCall(i2c_addr, "read_byte_data", register, data))
        return data[0]

    def write_byte_data(self, i2c_addr, register, value, force=None):
        self._transfer(i2c_addr, "write_byte_data", register, [("w", bytes([register, value]))])
        self.log.append(BusCall(i2c_addr, "write_byte_data", register, bytes([value])))

    def read_i2c_block_data(self, i2c_addr, register, length, force=None):
        if length > SMBUS_BLOCK_MAX:
            raise ValueError(f"Desired block length over {SMBUS_BLOCK_MAX} bytes")
        (data,) = self._transfer(i2c_addr, "read_i2c_block_data", register, [("w", bytes([register])), ("r", length)])
        self.log.append(BusCall(i2c_addr, "read_i2c_block_data", register, data))
        return list(data)

    def write_i2c_block_data(self, i2c_addr, register, data, force=None):
        if len(data) > SMBUS_BLOCK_MAX:
            raise ValueError(f"Data length cannot exceed {SMBUS_BLOCK_MAX} bytes")
        self._transfer(i2c_addr, "write_i2c_block_data", register, [("w", bytes([register, *data]))])
        self.log.append(BusCall(i2c_addr, "write_i2c_block_data", register, bytes(data)))

    def i2c_rdwr(self, *i2c_msgs):
        addresses = {msg.addr for msg in i2c_msgs}
        if len(addresses) != 1:
            raise ValueError("emulated i2c_rdwr takes messages to one address")
        (address,) = addresses
        segments = [("r", msg.len) if msg.flags & I2C_M_RD else ("w", bytes(msg)) for msg in i2c_msgs]
        reads = iter(self._transfer(address, "i2c_rdwr", None, segments))
        logged = []
        for msg, (kind, payload) in zip(i2c_msgs, segments):
            if kind == "r":
                data = next(reads)
                memmove(msg.buf, data, len(data))
                logged.append(("r", data))
            else:
                logged.append(("w", payload))
        self.log.append(BusCall(address, "i2c_rdwr", None, tuple(logged)))

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def writes(self, address):
        """(method, register, data) of the successful write calls to ``address``, in order."""
        return [
            (c.method, c.register, c.data)
            for c in self.log
            if c.address == address and c.error is None and c.method.startswith("write")
        ]
