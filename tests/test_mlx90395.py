"""MLX90395 driver against its command-level emulator, byte by byte."""

import numpy as np
import pytest

from magfg.drivers import DataReadyTimeout, FrameError, MLX90395
from magfg.drivers.mlx90395 import conversion_time_s, crc8
from magfg.emulation import EmulatedBus, FaultInjector, FaultRates, MLX90395Chip, SimClock
from magfg.emulation.mlx90395_chip import frame_crc


def constant_field(field_T):
    field = np.array(field_T, dtype=float)
    return lambda t: (field, np.zeros(3), np.zeros(3))


def setup(truth, faults=None, range_T=0.05, **driver_options):
    clock = SimClock()
    chip = MLX90395Chip(truth, clock=clock, faults=faults, range_T=range_T)
    bus = EmulatedBus(chip)
    mag = MLX90395(bus, clock=clock, sleep=clock.sleep, **driver_options)
    return mag, chip, bus, clock


def test_init_exits_resets_and_writes_gain_resolution_osr_filter():
    _, _, bus, _ = setup(constant_field([0, 0, 0]))
    calls = [(c.method, c.register, c.data) for c in bus.log]
    assert calls == [
        ("i2c_rdwr", None, (("w", b"\x80\x80"), ("r", b"\x02"))),  # EX; power-on RT reported once
        ("i2c_rdwr", None, (("w", b"\x80\xf0"), ("r", b"\x02"))),  # RT, acknowledged by the RT bit
        ("read_i2c_block_data", 0x00, b"\x00\x80"),  # REG0 after reset
        ("write_i2c_block_data", 0x00, b"\x00\x40"),  # GAIN_SEL = 4 in bits [7:4]
        ("read_i2c_block_data", 0x00, b"\x00\x40"),  # read back
        ("read_i2c_block_data", 0x04, b"\x00\x00"),  # REG2 after reset
        ("write_i2c_block_data", 0x04, b"\x07\xf1"),  # RES_Z,Y,X = 3 | DIG_FILT = 4 | OSR = 1
        ("read_i2c_block_data", 0x04, b"\x07\xf1"),
    ]


def test_single_measurement_commands_and_status_bytes():
    mag, _, bus, _ = setup(constant_field([1e-3, 2e-3, 3e-3]))
    start = len(bus.log)
    sample = mag.read()
    calls = bus.log[start:]
    assert calls[0].data == (("w", b"\x80\x3e"), ("r", b"\x20"))  # SM on X, Y, Z; SM mode bit
    polls = calls[1:-1]
    assert polls and all(c.data[0] == ("w", b"\x80") and len(c.data[1][1]) == 1 for c in polls)
    assert [c.data[1][1][0] & 0x01 for c in polls] == [0] * (len(polls) - 1) + [1]  # DRDY rises once
    assert len(calls[-1].data[1][1]) == 12  # status, CRC, X, Y, Z, T, V
    assert sample.status.drdy and not sample.status.single_mode and not sample.saturated


def test_lsb_at_the_configured_setting_is_the_rig_value(rig):
    mag, *_ = setup(constant_field([0, 0, 0]))
    assert mag.lsb_T == pytest.approx(2.5e-6, rel=1e-12)
    assert mag.lsb_T == pytest.approx(rig.magnetometer.lsb, rel=1e-9)


@pytest.mark.parametrize(
    "gain_sel, resolution, lsb_uT",
    [(4, 3, 2.5), (7, 0, 0.15625), (0, 2, 3.125), (8, 1, 3.125), (15, 3, 2.5), (3, 0, 0.390625)],
)
def test_readings_within_one_lsb_of_the_applied_field(rng, gain_sel, resolution, lsb_uT):
    lsb = lsb_uT * 1e-6
    for _ in range(5):
        field = rng.uniform(-0.9, 0.9, 3) * min(32768 * lsb, 0.05)
        mag, *_ = setup(constant_field(field), gain_sel=gain_sel, resolution=resolution)
        sample = mag.read()
        assert mag.lsb_T == pytest.approx(lsb, rel=1e-3)
        assert np.all(np.abs(sample.field_T - field) <= lsb)
        assert not sample.saturated


@pytest.mark.parametrize("crc", [crc8, frame_crc], ids=["driver", "emulator"])
def test_crc8_is_the_catalogue_crc8_opensafety(crc):
    # CRC-8/OPENSAFETY (poly 0x2F, init 0x00, refin/refout false, xorout 0x00): check 0x3E over "123456789".
    # CRC-8/AUTOSAR, the same polynomial with init and xorout 0xFF, checks 0xDF; poly 0x07 (CRC-8/SMBUS) 0xF4.
    assert crc(b"123456789") == 0x3E


@pytest.mark.parametrize("crc", [crc8, frame_crc], ids=["driver", "emulator"])
def test_crc8_of_a_frame_worked_by_hand(crc):
    # Frame: status 0x01 (DRDY), X = Y = Z = T = 0, V = 0x0100; CRC over the 10 data bytes.
    # The leading zero bytes leave the register at 0 (init 0). Byte 0x01: seven shifts move the
    # bit to 0x80, the eighth shifts it out and XORs the polynomial: 0x2F. Byte 0x00, eight shifts
    # (XOR 0x2F when the top bit leaves): 0x5E, 0xBC, 0x78^0x2F = 0x57, 0xAE, 0x5C^0x2F = 0x73,
    # 0xE6, 0xCC^0x2F = 0xE3, 0xC6^0x2F = 0xE9.
    data = bytes(8) + b"\x01\x00"
    assert crc(data[:-1]) == 0x2F
    assert crc(data) == 0xE9
    frame = bytes([0x01, 0xE9]) + data
    mag = MLX90395(EmulatedBus(MLX90395Chip(constant_field([0, 0, 0]), clock=SimClock())), clock=SimClock(),
                   sleep=lambda s: None)
    sample = mag._sample(0.0, frame)
    assert crc8(frame[2:]) == frame[1] and not sample.saturated and np.all(sample.raw == 0)


def test_crc8_detects_every_single_byte_corruption():
    frame = bytes(range(17, 27))
    crc = crc8(frame)
    assert crc8(frame + bytes([crc])) == 0  # remainder of a non-reflected CRC with its check byte
    for index in range(len(frame)):
        for mask in range(1, 256):
            corrupted = bytearray(frame)
            corrupted[index] ^= mask
            assert crc8(corrupted) != crc


def test_overflow_beyond_range_is_flagged_and_pinned_to_the_rail():
    mag, *_ = setup(constant_field([0.06, -0.001, -0.07]), range_T=0.05)
    sample = mag.read()
    assert sample.saturated and sample.status.overflow
    assert sample.raw[0] == 32767 and sample.raw[2] == -32768
    assert sample.field_T[1] == pytest.approx(-0.001, abs=2.5e-6)
    assert mag.faults.as_dict() == {"saturation": 1}


def test_stuck_data_ready_raises_after_the_bound_and_next_read_recovers():
    faults = FaultInjector(FaultRates(stuck=1.0), seed=3)
    mag, chip, _, clock = setup(constant_field([1e-3, 0, 0]), faults=faults, drdy_timeout_s=0.1)
    t0 = clock()
    with pytest.raises(DataReadyTimeout, match="stuck data-ready"):
        mag.read()
    assert 0.1 <= clock() - t0 <= 0.1 + 2 * mag.poll_s + 0.01
    faults.rates = FaultRates()
    assert mag.read().field_T[0] == pytest.approx(1e-3, abs=2.5e-6)
    assert mag.faults.as_dict() == {"stuck_drdy": 1} == dict(chip.faults.tally)


def test_corrupted_frames_are_detected_remeasured_then_refused():
    faults = FaultInjector(FaultRates(crc=1.0), seed=4)
    mag, chip, _, _ = setup(constant_field([1e-3, 0, 0]), faults=faults, crc_retries=2)
    with pytest.raises(FrameError, match="CRC wrong 3 times"):
        mag.read()
    assert mag.faults.as_dict() == {"crc": 3} == dict(chip.faults.tally)


def test_burst_mode_streams_each_new_conversion_once():
    mag, chip, bus, _ = setup(lambda t: (np.array([0.1 * t, 0.0, 0.0]), np.zeros(3), np.zeros(3)), burst=True)
    assert bus.log[-1].data == (("w", b"\x80\x1e"), ("r", b"\x80"))  # SB on X, Y, Z; burst mode bit
    samples = [mag.read() for _ in range(10)]
    assert all(s.status.burst_mode for s in samples)
    k = (np.array([s.field_T[0] for s in samples]) / 0.1 - chip.started_at) / conversion_time_s(1, 4)
    assert np.allclose(k, np.round(k), atol=0.01)  # field sampled at the end of each conversion
    assert np.all(np.diff(np.round(k)) == 1)  # every conversion read, none twice


def test_rejected_command_raises_and_is_counted():
    mag, *_ = setup(constant_field([0, 0, 0]), burst=True)
    with pytest.raises(FrameError, match="command 0x3E rejected"):
        mag.command(0x3E)  # single measurement while in burst mode
    assert mag.faults.as_dict() == {"command_error": 1}


class Silent:
    """A device at 0x0C that acknowledges everything and answers zeros."""

    address = 0x0C

    def transfer(self, segments):
        return [bytes(n) for kind, n in segments if kind == "r"]


def test_a_device_that_does_not_acknowledge_reset_is_not_taken_for_an_mlx90395():
    clock = SimClock()
    with pytest.raises(FrameError, match="no reset acknowledge"):
        MLX90395(EmulatedBus(Silent()), clock=clock, sleep=clock.sleep)


def test_settings_too_slow_for_the_timeout_are_refused():
    with pytest.raises(ValueError, match="conversion takes"):
        MLX90395(EmulatedBus(), osr=3, dig_filt=7, drdy_timeout_s=0.1)


def test_stuck_data_ready_in_burst_mode_exits_then_restarts_the_burst():
    faults = FaultInjector(seed=5)
    mag, chip, bus, clock = setup(constant_field([2e-3, 0, 0]), faults=faults, burst=True)
    faults.rates = FaultRates(stuck=1.0)
    with pytest.raises(DataReadyTimeout):
        mag.read()
    assert chip.mode is None  # the driver's recovery: exit
    faults.rates = FaultRates()
    sample = mag.read()  # burst started again first
    assert sample.status.burst_mode and sample.field_T[0] == pytest.approx(2e-3, abs=2.5e-6)
    assert mag.faults.as_dict() == {"stuck_drdy": 1} == dict(chip.faults.tally)
