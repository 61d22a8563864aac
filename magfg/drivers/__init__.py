"""I²C drivers for the rig's sensors: LSM6DS3 (accel + gyro) and MLX90395 (Hall)."""

from magfg.drivers.i2c import (
    DataReadyTimeout,
    FaultCounter,
    FrameError,
    I2CDevice,
    SensorBusError,
    SensorError,
    open_bus,
)
from magfg.drivers.lsm6ds3 import LSM6DS3, ImuSample
from magfg.drivers.mlx90395 import MLX90395, MagSample

__all__ = [
    "DataReadyTimeout",
    "FaultCounter",
    "FrameError",
    "I2CDevice",
    "ImuSample",
    "LSM6DS3",
    "MLX90395",
    "MagSample",
    "SensorBusError",
    "SensorError",
    "open_bus",
]
