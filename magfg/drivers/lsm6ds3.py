"""Driver for the STMicroelectronics LSM6DS3 accelerometer + gyroscope over I²C.

From the datasheet / ST's reference driver (LSM6DS3_ACC_GYRO_driver.h, LSM6DS3Sensor.h):
I²C address 0x6A (SA0 low) or 0x6B; WHO_AM_I (0x0F) = 0x69; CTRL1_XL 0x10 =
ODR_XL[7:4] | FS_XL[3:2] (00 ±2 g, 01 ±16 g, 10 ±4 g, 11 ±8 g) | BW_XL[1:0];
CTRL2_G 0x11 = ODR_G[7:4] | FS_G[3:2] (00 245, 01 500, 10 1000, 11 2000 dps) | FS_125[1];
ODR code 0011 = 52 Hz (no 50 Hz code exists); CTRL3_C 0x12 = BOOT[7] BDU[6] H_LACTIVE[5]
PP_OD[4] SIM[3] IF_INC[2] BLE[1] SW_RESET[0], reset value 0x04 (IF_INC set); STATUS_REG
0x1E = TDA[2] GDA[1] XLDA[0]; outputs little-endian int16, gyro X,Y,Z at 0x22..0x27 then
accel X,Y,Z at 0x28..0x2D; sensitivities 0.061/0.122/0.244/0.488 mg/LSB (±2/4/8/16 g)
and 4.375/8.75/17.5/35/70 mdps/LSB (±125/245/500/1000/2000 dps).

Assumptions: 1 mg = 9.80665e-3 m/s² (standard gravity, the unit's definition); SW_RESET
completion is detected by polling the self-clearing SW_RESET bit within a bound; BW_XL
is left 00 (bandwidth chosen by ODR). The FIFO is not used: each read takes the
newest sample from the output registers after data-ready.
"""

import time
from dataclasses import dataclass

import numpy as np

from magfg.drivers.i2c import FAULT_SATURATION, FAULT_STUCK_DRDY, DataReadyTimeout, FrameError, I2CDevice

CHIP = "LSM6DS3"
ADDRESSES = (0x6A, 0x6B)
WHO_AM_I = 0x0F
WHO_AM_I_VALUE = 0x69
CTRL1_XL = 0x10
CTRL2_G = 0x11
CTRL3_C = 0x12
STATUS_REG = 0x1E
OUTX_L_G = 0x22
OUTX_L_XL = 0x28
OUTPUT_BYTES = 12  # gyro X,Y,Z then accel X,Y,Z, 2 bytes each

CTRL3_BOOT = 0x80
CTRL3_BDU = 0x40
CTRL3_IF_INC = 0x04
CTRL3_SW_RESET = 0x01
CTRL3_RESET_VALUE = 0x04
STATUS_XLDA = 0x01
STATUS_GDA = 0x02

ODR_52HZ = 0x3  # ODR_XL / ODR_G code, bits [7:4]
ODR_HZ = {0x1: 13.0, 0x2: 26.0, 0x3: 52.0, 0x4: 104.0, 0x5: 208.0, 0x6: 416.0, 0x7: 833.0, 0x8: 1660.0, 0x9: 3330.0, 0xA: 6660.0}  # 9, A: accel only

STANDARD_GRAVITY = 9.80665  # m/s² per g
# FS_XL code -> (full scale in g, sensitivity in mg/LSB)
ACCEL_FS = {0b00: (2, 0.061), 0b10: (4, 0.122), 0b11: (8, 0.244), 0b01: (16, 0.488)}
# FS_G code -> (full scale in dps, sensitivity in mdps/LSB); FS_125 = 1 overrides FS_G
GYRO_FS = {0b00: (245, 8.75), 0b01: (500, 17.5), 0b10: (1000, 35.0), 0b11: (2000, 70.0)}
GYRO_FS_125 = (125, 4.375)
CTRL2_FS_125 = 0x02
INT16_MIN, INT16_MAX = -32768, 32767


def accel_lsb_mps2(ctrl1_xl):
    """Accelerometer sensitivity, m/s² per LSB, for a CTRL1_XL value."""
    _, mg_per_lsb = ACCEL_FS[(ctrl1_xl >> 2) & 0b11]
    return mg_per_lsb * 1e-3 * STANDARD_GRAVITY


def gyro_lsb_radps(ctrl2_g):
    """Gyroscope sensitivity, rad/s per LSB, for a CTRL2_G value."""
    _, mdps_per_lsb = GYRO_FS_125 if ctrl2_g & CTRL2_FS_125 else GYRO_FS[(ctrl2_g >> 2) & 0b11]
    return np.deg2rad(mdps_per_lsb * 1e-3)


@dataclass(frozen=True)
class ImuSample:
    """One LSM6DS3 reading, sensor frame (chip axes).

    accel_mps2: (3,) specific force, m/s². gyro_radps: (3,) angular rate, rad/s.
    *_raw: the int16 register values. A saturated axis sits at an int16 rail: its value
    is a bound on the truth, not the truth, and the flag says so.
    """

    t: float  # s, driver clock when the output registers were read
    accel_mps2: np.ndarray
    gyro_radps: np.ndarray
    accel_raw: np.ndarray
    gyro_raw: np.ndarray
    accel_saturated: bool
    gyro_saturated: bool


def _at_rail(raw):
    return bool(np.any((raw == INT16_MIN) | (raw == INT16_MAX)))


class LSM6DS3:
    """LSM6DS3 at 52 Hz: software reset, BDU + auto-increment, chosen full scales.

    Construction checks WHO_AM_I and configures the chip; :meth:`read` waits for
    XLDA and GDA (at most ``drdy_timeout_s``) and reads gyro + accel in one block.
    """

    def __init__(
        self,
        bus,
        address=0x6A,
        *,
        accel_range_g=2,
        gyro_range_dps=245,
        retries=3,
        drdy_timeout_s=0.1,
        poll_s=0.001,
        reset_timeout_s=0.05,
        faults=None,
        clock=time.monotonic,
        sleep=time.sleep,
    ):
        if address not in ADDRESSES:
            raise ValueError(f"{CHIP} address must be 0x6A or 0x6B, got 0x{address:02X}")
        fs_xl = [code for code, (g, _) in ACCEL_FS.items() if g == accel_range_g]
        if not fs_xl:
            raise ValueError(f"{CHIP} accel range must be one of 2, 4, 8, 16 g, got {accel_range_g}")
        if gyro_range_dps == GYRO_FS_125[0]:
            fs_g_bits = CTRL2_FS_125
        else:
            fs_g = [code for code, (dps, _) in GYRO_FS.items() if dps == gyro_range_dps]
            if not fs_g:
                raise ValueError(f"{CHIP} gyro range must be one of 125, 245, 500, 1000, 2000 dps, got {gyro_range_dps}")
            fs_g_bits = fs_g[0] << 2
        self.ctrl1_xl = (ODR_52HZ << 4) | (fs_xl[0] << 2)
        self.ctrl2_g = (ODR_52HZ << 4) | fs_g_bits
        self.ctrl3_c = CTRL3_BDU | CTRL3_IF_INC
        self.device = I2CDevice(bus, address, CHIP, retries=retries, faults=faults, sleep=sleep)
        self.faults = self.device.faults
        self.drdy_timeout_s = drdy_timeout_s
        self.poll_s = poll_s
        self.reset_timeout_s = reset_timeout_s
        self._clock = clock
        self._sleep = sleep
        self.init()

    @property
    def accel_lsb_mps2(self):
        return accel_lsb_mps2(self.ctrl1_xl)

    @property
    def gyro_lsb_radps(self):
        return gyro_lsb_radps(self.ctrl2_g)

    @property
    def odr_hz(self):
        return ODR_HZ[self.ctrl1_xl >> 4]

    def init(self):
        """Check identity, software-reset, then write CTRL3_C, CTRL1_XL, CTRL2_G."""
        who = self.device.read_byte(WHO_AM_I)
        if who != WHO_AM_I_VALUE:
            raise FrameError(CHIP, self.device.address, f"WHO_AM_I reads 0x{who:02X}, expected 0x{WHO_AM_I_VALUE:02X}")
        self.device.write_byte(CTRL3_C, CTRL3_RESET_VALUE | CTRL3_SW_RESET)
        deadline = self._clock() + self.reset_timeout_s
        while self.device.read_byte(CTRL3_C) & CTRL3_SW_RESET:
            if self._clock() > deadline:
                raise DataReadyTimeout(CHIP, self.device.address, f"SW_RESET still set after {self.reset_timeout_s} s")
            self._sleep(self.poll_s)
        self.device.write_byte(CTRL3_C, self.ctrl3_c)
        self.device.write_byte(CTRL1_XL, self.ctrl1_xl)
        self.device.write_byte(CTRL2_G, self.ctrl2_g)

    def read(self):
        """The next sample (:class:`ImuSample`); raises :class:`DataReadyTimeout` if stuck.

        Data-ready is stuck when a status poll begun after the ``drdy_timeout_s`` bound
        still shows XLDA/GDA low. The driver then reads the whole output block once and
        discards it (completing any output pair that block data update may hold half read,
        and clearing the data-ready state), and only when that recovery read went through
        counts the fault and raises; a recovery that fails raises the bus error instead.
        """
        ready = STATUS_XLDA | STATUS_GDA
        deadline = self._clock() + self.drdy_timeout_s
        while True:
            late = self._clock() > deadline
            if self.device.read_byte(STATUS_REG) & ready == ready:
                break
            if late:
                self.device.read_block(OUTX_L_G, OUTPUT_BYTES)
                self.faults.record(FAULT_STUCK_DRDY)
                raise DataReadyTimeout(
                    CHIP, self.device.address, f"XLDA/GDA not set within {self.drdy_timeout_s} s (stuck data-ready)"
                )
            self._sleep(self.poll_s)
        t = self._clock()
        raw = np.frombuffer(self.device.read_block(OUTX_L_G, OUTPUT_BYTES), dtype="<i2").astype(np.int64)
        gyro_raw, accel_raw = raw[:3], raw[3:]
        sample = ImuSample(
            t=t,
            accel_mps2=accel_raw * self.accel_lsb_mps2,
            gyro_radps=gyro_raw * self.gyro_lsb_radps,
            accel_raw=accel_raw,
            gyro_raw=gyro_raw,
            accel_saturated=_at_rail(accel_raw),
            gyro_saturated=_at_rail(gyro_raw),
        )
        if sample.accel_saturated or sample.gyro_saturated:
            self.faults.record(FAULT_SATURATION)
        return sample
