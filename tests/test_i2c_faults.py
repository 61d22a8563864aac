"""Bus faults: bounded retries, clear errors, and a driver account equal to what was injected."""

import ast
import errno
from pathlib import Path

import numpy as np
import pytest

from magfg.drivers import (
    LSM6DS3,
    MLX90395,
    DataReadyTimeout,
    FaultCounter,
    I2CDevice,
    SensorBusError,
    SensorError,
    open_bus,
)
from magfg.emulation import EmulatedBus, FaultInjector, FaultRates, LSM6DS3Chip, MLX90395Chip, SimClock


def truth(t):
    return np.array([2e-3, -1e-3, 4e-3]), np.array([0.0, 0.3, 9.81]), np.array([0.01, 0.0, -0.02])


@pytest.mark.parametrize("code", [errno.EREMOTEIO, errno.ENXIO, errno.EIO, errno.ETIMEDOUT])
def test_permanent_fault_raises_after_the_retry_bound(code):
    clock = SimClock()
    faults = FaultInjector(FaultRates(nack=1.0), seed=0, nack_errnos=(code,))
    bus = EmulatedBus(LSM6DS3Chip(truth, clock=clock, faults=faults))
    with pytest.raises(SensorBusError) as caught:
        LSM6DS3(bus, clock=clock, sleep=clock.sleep, retries=3)
    error = caught.value
    name = errno.errorcode[code]
    assert (error.chip, error.address, error.register, error.errno, error.attempts) == ("LSM6DS3", 0x6A, 0x0F, code, 4)
    for part in ("LSM6DS3", "0x6A", "register 0x0F", name, "4 time(s)"):
        assert part in str(error)
    assert [c.error for c in bus.log] == [name] * 4
    assert dict(faults.tally) == {name: 4}
    assert clock() == pytest.approx(0.001 * (1 + 2 + 3))  # backoff grows, and is bounded


def test_absent_device_is_enxio_naming_the_address():
    clock = SimClock()
    with pytest.raises(SensorBusError, match=r"MLX90395 at I2C address 0x0C: .* ENXIO") as caught:
        MLX90395(EmulatedBus(), clock=clock, sleep=clock.sleep, retries=2)
    assert caught.value.attempts == 3


class FailingBus:
    """A bus whose every call fails with one errno."""

    def __init__(self, code):
        self.code, self.calls = code, 0

    def read_byte_data(self, address, register, force=None):
        self.calls += 1
        raise OSError(self.code, "failing bus")


def test_non_transient_errors_are_not_retried():
    bus = FailingBus(errno.EINVAL)
    device = I2CDevice(bus, 0x6A, "LSM6DS3", retries=5, sleep=lambda s: None)
    with pytest.raises(SensorBusError, match="EINVAL"):
        device.read_byte(0x0F)
    assert bus.calls == 1 and device.faults.as_dict() == {"EINVAL": 1}


def test_transient_fault_then_success_is_counted_and_hidden():
    clock = SimClock()
    faults = FaultInjector(FaultRates(nack=1.0), seed=0)
    chip = LSM6DS3Chip(truth, clock=clock, faults=faults)
    device = I2CDevice(EmulatedBus(chip), 0x6A, "LSM6DS3", retries=3, sleep=clock.sleep)
    original = faults.maybe_nack
    calls = []

    def two_nacks(name):
        calls.append(name)
        if len(calls) <= 2:
            original(name)

    faults.maybe_nack = two_nacks
    assert device.read_byte(0x0F) == 0x69
    assert device.faults.total == 2 == sum(faults.tally.values())
    assert device.faults.as_dict() == dict(faults.tally)


def run_with_random_faults(n_reads, seed):
    clock = SimClock()
    rates = FaultRates(nack=0.03, crc=0.05, stuck=0.03, saturation=0.05)
    imu_faults = FaultInjector(rates, seed=seed)
    mag_faults = FaultInjector(rates, seed=seed + 1)
    bus = EmulatedBus(
        LSM6DS3Chip(truth, clock=clock, faults=imu_faults), MLX90395Chip(truth, clock=clock, faults=mag_faults)
    )
    imu = LSM6DS3(bus, clock=clock, sleep=clock.sleep, drdy_timeout_s=0.1)
    mag = MLX90395(bus, clock=clock, sleep=clock.sleep, drdy_timeout_s=0.1)
    errors = {"imu": 0, "mag": 0}
    for _ in range(n_reads):
        for name, driver in (("imu", imu), ("mag", mag)):
            try:
                driver.read()
            except SensorError:
                errors[name] += 1
    return imu, mag, imu_faults, mag_faults, errors


def test_driver_accounts_equal_the_injected_tallies_exactly():
    imu, mag, imu_faults, mag_faults, errors = run_with_random_faults(400, seed=7)
    assert imu.faults.as_dict() == dict(imu_faults.tally)
    assert mag.faults.as_dict() == dict(mag_faults.tally)
    seen = set(imu.faults.as_dict()) | set(mag.faults.as_dict())
    assert {"EREMOTEIO", "ENXIO", "crc", "stuck_drdy", "saturation"} <= seen  # every kind exercised
    assert errors["imu"] >= imu.faults["stuck_drdy"] and errors["mag"] >= mag.faults["stuck_drdy"]


class LoadedClock(SimClock):
    """A simulated clock on a loaded machine: now and then a sleep overshoots by up to 0.3 s."""

    def __init__(self, seed):
        super().__init__()
        self.rng = np.random.default_rng(seed)

    def sleep(self, dt):
        super().sleep(dt + (self.rng.uniform(0, 0.3) if self.rng.random() < 0.02 else 0.0))


@pytest.mark.parametrize("clock_kind", ["steady", "loaded"])
def test_fault_rate_0_3_counts_match_kind_by_kind_and_each_stuck_fault_fails_one_read(clock_kind):
    clock = SimClock() if clock_kind == "steady" else LoadedClock(seed=11)
    rates = FaultRates(nack=0.3, crc=0.3, stuck=0.3, saturation=0.3)
    injectors = [FaultInjector(seed=21), FaultInjector(seed=22)]
    bus = EmulatedBus(LSM6DS3Chip(truth, clock=clock, faults=injectors[0]),
                      MLX90395Chip(truth, clock=clock, faults=injectors[1]))
    drivers = [LSM6DS3(bus, clock=clock, sleep=clock.sleep), MLX90395(bus, clock=clock, sleep=clock.sleep)]
    for injector in injectors:  # faults from here on: read as the live reader does
        injector.rates = rates
    timeouts = [0, 0]
    for _ in range(300):
        for i, driver in enumerate(drivers):
            try:
                driver.read()
            except DataReadyTimeout:
                timeouts[i] += 1
            except SensorError:
                pass
    for driver, injector, n_timeouts in zip(drivers, injectors, timeouts):
        assert driver.faults.as_dict() == dict(injector.tally)
        assert {"EREMOTEIO", "ENXIO", "stuck_drdy", "saturation"} <= set(injector.tally)
        assert driver.faults["stuck_drdy"] == n_timeouts > 30
    assert drivers[1].faults["crc"] > 30


def test_the_emulators_import_nothing_from_the_drivers():
    package = Path(__file__).resolve().parents[1] / "magfg" / "emulation"
    modules = sorted(package.glob("*.py"))
    assert len(modules) >= 4
    for path in modules:
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            elif isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            else:
                continue
            assert not any(n == "magfg.drivers" or n.startswith("magfg.drivers.") for n in names), (path.name, names)


def test_fault_summary_is_readable():
    counter = FaultCounter()
    assert counter.summary() == "no faults"
    for kind in ("crc", "EREMOTEIO", "crc"):
        counter.record(kind)
    assert counter.summary() == "1 EREMOTEIO, 2 crc" and counter.total == 3


def test_open_bus_names_a_missing_device():
    number = next(n for n in range(200, 256) if not Path(f"/dev/i2c-{n}").exists())
    with pytest.raises(FileNotFoundError, match=f"/dev/i2c-{number} does not exist"):
        open_bus(number)
