"""Register/command-level emulators of the rig's sensor chips on an emulated I²C bus."""

from magfg.emulation.bus import BusCall, EmulatedBus, FaultInjector, FaultRates, SimClock
from magfg.emulation.lsm6ds3_chip import LSM6DS3Chip
from magfg.emulation.mlx90395_chip import MLX90395Chip

__all__ = ["BusCall", "EmulatedBus", "FaultInjector", "FaultRates", "LSM6DS3Chip", "MLX90395Chip", "SimClock"]
