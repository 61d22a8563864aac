"""LSM6DS3 driver against its register-level emulator, byte by byte."""

import numpy as np
import pytest

from magfg.drivers import DataReadyTimeout, FrameError, LSM6DS3
from magfg.emulation import EmulatedBus, FaultInjector, FaultRates, LSM6DS3Chip, SimClock

G0 = 9.80665  # m/s² per g: the unit of the datasheet's mg/LSB


def constant_truth(force_mps2=(0.0, 0.0, 9.81), rate_radps=(0.0, 0.0, 0.0)):
    force, rate = np.array(force_mps2, dtype=float), np.array(rate_radps, dtype=float)
    return lambda t: (np.zeros(3), force, rate)


def setup(truth, faults=None, **driver_options):
    clock = SimClock()
    chip = LSM6DS3Chip(truth, clock=clock, faults=faults)
    bus = EmulatedBus(chip)
    imu = LSM6DS3(bus, clock=clock, sleep=clock.sleep, **driver_options)
    return imu, chip, bus, clock


def test_init_checks_who_am_i_resets_and_writes_datasheet_configuration():
    _, _, bus, _ = setup(constant_truth())
    assert bus.log[0].method == "read_byte_data" and bus.log[0].register == 0x0F
    assert bus.writes(0x6A) == [
        ("write_byte_data", 0x12, bytes([0x05])),  # CTRL3_C: SW_RESET (IF_INC kept)
        ("write_byte_data", 0x12, bytes([0x44])),  # CTRL3_C: BDU | IF_INC
        ("write_byte_data", 0x10, bytes([0x30])),  # CTRL1_XL: ODR 52 Hz, ±2 g
        ("write_byte_data", 0x11, bytes([0x30])),  # CTRL2_G: ODR 52 Hz, 245 dps
    ]


@pytest.mark.parametrize(
    "accel_g, gyro_dps, ctrl1, ctrl2",
    [(4, 2000, 0x38, 0x3C), (8, 500, 0x3C, 0x34), (16, 1000, 0x34, 0x38), (2, 125, 0x30, 0x32)],
)
def test_full_scale_codes(accel_g, gyro_dps, ctrl1, ctrl2):
    _, _, bus, _ = setup(constant_truth(), accel_range_g=accel_g, gyro_range_dps=gyro_dps)
    assert bus.writes(0x6A)[-2:] == [("write_byte_data", 0x10, bytes([ctrl1])), ("write_byte_data", 0x11, bytes([ctrl2]))]


def test_wrong_identity_is_refused():
    clock = SimClock()
    chip = LSM6DS3Chip(constant_truth(), clock=clock)
    chip.regs[0x0F] = 0x6A  # an LSM6DSL answers this
    with pytest.raises(FrameError, match="WHO_AM_I reads 0x6A, expected 0x69"):
        LSM6DS3(EmulatedBus(chip), clock=clock, sleep=clock.sleep)


def test_sensitivities_are_the_datasheet_values_and_the_rig_values(rig):
    imu, *_ = setup(constant_truth())
    assert imu.accel_lsb_mps2 == pytest.approx(0.061e-3 * G0, rel=1e-12)
    assert imu.gyro_lsb_radps == pytest.approx(np.deg2rad(8.75e-3), rel=1e-12)
    assert imu.odr_hz == 52.0
    assert imu.accel_lsb_mps2 == pytest.approx(rig.imu.accel_lsb, rel=1e-4)
    assert imu.gyro_lsb_radps == pytest.approx(rig.imu.gyro_lsb, rel=1e-4)
    assert 32768 * imu.accel_lsb_mps2 == pytest.approx(rig.imu.accel_range, rel=1e-3)


@pytest.mark.parametrize(
    "accel_g, gyro_dps, mg_per_lsb, mdps_per_lsb",
    [(2, 245, 0.061, 8.75), (4, 500, 0.122, 17.5), (8, 1000, 0.244, 35.0), (16, 2000, 0.488, 70.0), (2, 125, 0.061, 4.375)],
)
def test_readings_within_one_lsb_of_truth(rng, accel_g, gyro_dps, mg_per_lsb, mdps_per_lsb):
    accel_lsb, gyro_lsb = mg_per_lsb * 1e-3 * G0, np.deg2rad(mdps_per_lsb * 1e-3)
    for _ in range(5):
        force = rng.uniform(-0.9, 0.9, 3) * 32768 * accel_lsb
        rate = rng.uniform(-0.9, 0.9, 3) * 32768 * gyro_lsb
        imu, *_ = setup(constant_truth(force, rate), accel_range_g=accel_g, gyro_range_dps=gyro_dps)
        sample = imu.read()
        assert np.all(np.abs(sample.accel_mps2 - force) <= accel_lsb)
        assert np.all(np.abs(sample.gyro_radps - rate) <= gyro_lsb)
        assert not (sample.accel_saturated or sample.gyro_saturated)


def test_each_read_is_the_next_sample_on_the_52_hz_grid():
    imu, chip, *_ = setup(lambda t: (np.zeros(3), np.array([5.0 * t, 0.0, 9.81]), np.zeros(3)))
    samples = [imu.read() for _ in range(20)]
    k = (np.array([s.accel_mps2[0] for s in samples]) / 5.0 - chip.accel.started_at) * 52.0
    assert np.allclose(k, np.round(k), atol=0.01)  # each reading is one sample of the ODR grid...
    assert np.all(np.diff(np.round(k)) == 1)  # ...the next one: none skipped, none repeated
    sample_times = chip.accel.started_at + np.round(k) / 52.0
    delays = np.array([s.t for s in samples]) - sample_times
    assert np.all((delays >= 0) & (delays <= imu.poll_s + 1e-9))  # read within one poll of data-ready


@pytest.mark.parametrize("sign, rail", [(1, 32767), (-1, -32768)])
def test_saturated_axis_sits_at_the_rail_and_is_flagged(sign, rail):
    imu, *_ = setup(constant_truth((sign * 3 * G0, 0.0, 0.0)))
    sample = imu.read()
    assert sample.accel_raw[0] == rail and sample.accel_saturated and not sample.gyro_saturated
    assert imu.faults.as_dict() == {"saturation": 1}


def test_stuck_data_ready_raises_after_the_bound():
    faults = FaultInjector(FaultRates(stuck=1.0), seed=1)
    imu, chip, _, clock = setup(constant_truth(), faults=faults, drdy_timeout_s=0.1)
    t0 = clock()
    with pytest.raises(DataReadyTimeout, match="stuck data-ready"):
        imu.read()
    assert 0.1 <= clock() - t0 <= 0.1 + 2 * imu.poll_s
    assert imu.faults.as_dict() == {"stuck_drdy": 1} == dict(chip.faults.tally)


def raw_read(chip, register, length):
    (data,) = chip.transfer([("w", bytes([register])), ("r", length)])
    return data


def accel_x_read_bytewise(ctrl3_c):
    """Accel X read as low byte, then high byte three samples later; m/s², and the LSB."""
    clock = SimClock()
    chip = LSM6DS3Chip(lambda t: (np.zeros(3), np.array([20.0 * t, 0.0, 0.0]), np.zeros(3)), clock=clock)
    chip.transfer([("w", bytes([0x12, ctrl3_c]))])
    chip.transfer([("w", bytes([0x10, 0x30]))])
    clock.sleep(10.5 / 52)
    low = raw_read(chip, 0x28, 1)
    clock.sleep(3 / 52)
    high = raw_read(chip, 0x29, 1)
    lsb = 0.061e-3 * G0
    return int.from_bytes(low + high, "little", signed=True) * lsb, lsb


def test_bdu_keeps_an_output_pair_whole_and_its_absence_tears_it():
    value, lsb = accel_x_read_bytewise(0x44)  # BDU | IF_INC
    assert value == pytest.approx(20.0 * 10 / 52, abs=lsb)
    value, lsb = accel_x_read_bytewise(0x04)  # IF_INC only: low byte of sample 10, high byte of sample 13
    assert abs(value - 20.0 * 10 / 52) > lsb and abs(value - 20.0 * 13 / 52) > lsb


def test_auto_increment_off_repeats_the_register():
    clock = SimClock()
    chip = LSM6DS3Chip(constant_truth(), clock=clock)
    assert raw_read(chip, 0x0F, 3) == bytes([0x69, 0x00, 0x00])  # WHO_AM_I, CTRL1_XL, CTRL2_G after reset
    chip.transfer([("w", bytes([0x12, 0x00]))])  # IF_INC off
    assert raw_read(chip, 0x0F, 3) == bytes([0x69] * 3)
