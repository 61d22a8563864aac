"""The sensor-reading process: reads the chips (or replays a recording) and queues timestamped readings.

GTSAM holds the GIL while it solves, so readings are taken in a separate process
(``multiprocessing``, spawn) and passed to the pipeline over a bounded queue. When the
queue is full the reading is dropped and counted ("queue overflow"), never waited for.
Queue protocol: ``Ready(t0)``, then ``Delivery`` items, then ``End``; the final
``ReaderReport`` (the reader's own account, the drivers' fault counts and, when
emulating, the injectors' tallies) goes over a second queue. Every wait has a timeout.
Sensor sets open on the host's clock, or on a simulated one (``open(clock)``, a
``magfg.emulation.SimClock``) for ``sim_reader.SimulatedReader``, which runs the same
loop in the main process with no wall-clock time at all.
"""

import multiprocessing
import queue
import signal
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from magfg.drivers import LSM6DS3, MLX90395, DataReadyTimeout, FrameError, SensorBusError, SensorError, open_bus
from magfg.drivers.i2c import FAULT_COMMAND_ERROR, FAULT_CRC, errno_kind
from magfg.live.account import StreamAccount
from magfg.live.readings import IMU, MAGNETOMETER, Delivery, End, ImuReading, MagReading, Ready, replay_times

QUEUE_OVERFLOW = "queue overflow (solver behind)"
MAX_CONSECUTIVE_FAILURES = 100  # failed reads in a row of one sensor before the reader gives up
END_PUT_TIMEOUT_S = 10.0
READY_TIMEOUT_S = 60.0  # s for the reader process to start and bring up its sensors
FINISH_TIMEOUT_S = 15.0


@dataclass
class ReaderReport:
    """What the reader process did: its per-stream accounts, fault counts by chip, and any error."""

    accounts: dict = field(default_factory=lambda: {MAGNETOMETER: StreamAccount(), IMU: StreamAccount()})
    faults: dict = field(default_factory=dict)  # chip -> {kind: count}, the drivers' FaultCounters
    injected: dict | None = None  # chip -> {kind: count}, the emulators' tallies (emulation only)
    error: str | None = None


# --- sensor sets (built in the main process, opened in the reader) -------------------------------

def timing(clock=None):
    """(clock, sleep, wait(stop, s) -> stopped): the host's monotonic clock, or the simulated ``clock``."""
    if clock is None:
        return time.monotonic, time.sleep, lambda stop, seconds: stop.wait(seconds)

    def wait(stop, seconds):
        clock.sleep(seconds)
        return stop.is_set()

    return clock, clock.sleep, wait


def _failure_reason(exc, before, after):
    """Account reason for a failed read, from the exception and the fault counts before / after it."""
    if isinstance(exc, DataReadyTimeout):
        return "read failed: stuck data-ready"
    if isinstance(exc, SensorBusError):
        return f"read failed: bus error {errno_kind(exc.errno)}"
    if isinstance(exc, FrameError):
        for kind, reason in ((FAULT_CRC, "CRC wrong on every retry"), (FAULT_COMMAND_ERROR, "command rejected")):
            if after.get(kind, 0) > before.get(kind, 0):
                return f"read failed: {reason}"
    return "read failed: frame error"


class _DriverSensors:
    """LSM6DS3 + MLX90395 drivers on a bus, read once each per tick at ``rate`` Hz."""

    def __init__(self, bus, imu_address, mag_address, rate, injectors=None, on_start=None, clock=None):
        self.bus = bus
        self.rate = rate
        self.injectors = injectors
        self._on_start = on_start
        self.clock, sleep, self._wait = timing(clock)
        self.imu = LSM6DS3(bus, address=imu_address, clock=self.clock, sleep=sleep)
        self.mag = MLX90395(bus, address=mag_address, clock=self.clock, sleep=sleep)

    def start(self, t0):
        if self._on_start is not None:
            self._on_start(t0)

    def _attempt(self, driver, convert):
        before = driver.faults.as_dict()
        try:
            return convert(driver.read())
        except SensorError as exc:
            return _failure_reason(exc, before, driver.faults.as_dict())

    def readings(self, t_end, stop):
        """Yield (stream, reading or failure reason) until ``t_end`` (monotonic s) or ``stop``."""
        period = 1.0 / self.rate
        next_tick = self.clock()
        while not stop.is_set() and self.clock() < t_end:
            yield IMU, self._attempt(self.imu, lambda s: ImuReading(s.t, s.accel_mps2, s.gyro_radps,
                                                                    s.accel_saturated, s.gyro_saturated))
            yield MAGNETOMETER, self._attempt(self.mag, lambda s: MagReading(s.t, s.field_T, s.saturated))
            next_tick += period
            delay = next_tick - self.clock()
            if delay > 0:
                self._wait(stop, min(delay, period))
            else:  # fell behind (e.g. a stuck data-ready wait): restart the schedule from now
                next_tick = self.clock()

    def faults(self):
        return {"LSM6DS3": self.imu.faults.as_dict(), "MLX90395": self.mag.faults.as_dict()}

    def injected(self):
        if self.injectors is None:
            return None
        return {chip: {k: n for k, n in sorted(inj.tally.items()) if n} for chip, inj in self.injectors.items()}

    def close(self):
        self.bus.close()


@dataclass(frozen=True)
class HardwareSensors:
    """The rig's chips on /dev/i2c-``bus``."""

    bus: int
    rate: float
    imu_address: int = 0x6A
    mag_address: int = 0x0C

    def open(self, clock=None):
        bus = open_bus(self.bus)
        try:
            return _DriverSensors(bus, self.imu_address, self.mag_address, self.rate, clock=clock)
        except BaseException:
            bus.close()
            raise


@dataclass(frozen=True)
class EmulatedSensors:
    """Emulated chips on an emulated bus, driven by ``Physics`` of an ``EmulatedRig``, with injected faults."""

    emulated: object  # EmulatedRig
    rate: float

    def open(self, clock=None):
        from magfg.emulation import EmulatedBus, FaultInjector, FaultRates, LSM6DS3Chip, MLX90395Chip
        from magfg.live.emulated import Physics

        f = self.emulated.fault_rate
        rates = FaultRates(nack=f, crc=f, stuck=f, saturation=f)
        seed = self.emulated.seed
        injectors = {"LSM6DS3": FaultInjector(rates, seed=seed + 1), "MLX90395": FaultInjector(rates, seed=seed + 2)}
        physics = Physics(self.emulated, noise_seed=seed + 3)
        chip_clock = timing(clock)[0]
        bus = EmulatedBus(LSM6DS3Chip(physics, faults=injectors["LSM6DS3"], clock=chip_clock),
                          MLX90395Chip(physics, faults=injectors["MLX90395"], clock=chip_clock))
        return _DriverSensors(bus, 0x6A, 0x0C, self.rate, injectors, on_start=lambda t0: setattr(physics, "t0", t0),
                              clock=clock)


class _Replay:
    """A recording's readings, each released at its replay time (``readings.replay_times``)."""

    def __init__(self, spec, clock=None):
        self.spec = spec
        self.times = None
        self.clock, _, self._wait = timing(clock)

    def start(self, t0):
        self.times = replay_times(self.spec.t, t0)

    def readings(self, t_end, stop):
        s = self.spec
        for i, t in enumerate(self.times):
            if stop.is_set() or t > t_end:
                return
            while (delay := t - self.clock()) > 0:
                if self._wait(stop, delay):
                    return
            gyro = None if s.gyro is None else s.gyro[i]  # a recording without a gyroscope replays none
            yield IMU, ImuReading(float(t), s.accel[i], gyro, bool(s.accel_saturated[i]), bool(s.gyro_saturated[i]))
            yield MAGNETOMETER, MagReading(float(t), s.mag[i], bool(s.mag_saturated[i]))

    def faults(self):
        return {}

    def injected(self):
        return None

    def close(self):
        pass


@dataclass(frozen=True)
class ReplayedSensors:
    """A recording's IMU and magnetometer readings replayed in real time (arrays as in ``Recording``)."""

    t: np.ndarray
    accel: np.ndarray
    mag: np.ndarray
    gyro: np.ndarray | None
    mag_saturated: np.ndarray
    accel_saturated: np.ndarray
    gyro_saturated: np.ndarray

    @classmethod
    def of(cls, recording):
        return cls(recording.t, recording.accel, recording.mag, recording.gyro, recording.flags("mag_saturated"),
                   recording.flags("accel_saturated"), recording.flags("gyro_saturated"))

    def open(self, clock=None):
        return _Replay(self, clock)


# --- the reader process -----------------------------------------------------------------------------

class ReaderTally:
    """The reader's bookkeeping of each outcome: its per-stream account, running totals, failure streaks."""

    def __init__(self, report):
        self.report = report
        self.failed = self.overflowed = 0
        self.in_a_row = {MAGNETOMETER: 0, IMU: 0}

    def take(self, stream, outcome, put):
        """Account one reading (or failure reason); ``put(Delivery)`` raises queue.Full. False: give up."""
        account = self.report.accounts[stream]
        account.read += 1
        if isinstance(outcome, str):
            account.drop(outcome)
            self.failed += 1
            self.in_a_row[stream] += 1
            if self.in_a_row[stream] >= MAX_CONSECUTIVE_FAILURES:
                self.report.error = f"{stream}: {self.in_a_row[stream]} reads in a row failed (last: {outcome}); stopped"
                return False
            return True
        self.in_a_row[stream] = 0
        try:
            put(Delivery(stream, outcome, self.failed, self.overflowed))
        except queue.Full:
            account.drop(QUEUE_OVERFLOW)
            self.overflowed += 1
        return True


def _read_loop(sensors, t_end, data, stop, report):
    tally = ReaderTally(report)
    parent = multiprocessing.parent_process()
    for stream, outcome in sensors.readings(t_end, stop):
        if parent is not None and not parent.is_alive():
            report.error = "the main process is gone; stopped"
            return
        if not tally.take(stream, outcome, data.put_nowait):
            return


def reader_main(spec, seconds, data, results, stop):
    """Entry point of the reader process (see module docstring); ``seconds`` None: until ``stop``."""
    for signum in (signal.SIGINT, signal.SIGTERM):  # Ctrl-C and SIGTERM to the group: the main process stops us
        signal.signal(signum, signal.SIG_IGN)
    report = ReaderReport()
    sensors = None
    try:
        sensors = spec.open()
        t0 = time.monotonic()
        sensors.start(t0)
        data.put(Ready(t0), timeout=END_PUT_TIMEOUT_S)
        _read_loop(sensors, np.inf if seconds is None else t0 + seconds, data, stop, report)
    except (SensorError, OSError, ValueError) as exc:
        report.error = str(exc)
    except Exception:  # a bug: report it whole rather than die silently
        report.error = "reader process failed:\n" + traceback.format_exc()
    finally:
        if sensors is not None:
            report.faults, report.injected = sensors.faults(), sensors.injected()
            sensors.close()
        try:
            data.put(End(), timeout=END_PUT_TIMEOUT_S)
        except queue.Full:
            report.error = (report.error or "") + " (end marker not delivered: the main process stopped reading)"
        results.put(report)


class ReaderProcess:
    """The reader process seen from the main process; a context manager that always cleans up."""

    def __init__(self, spec, seconds=None, queue_size=256):
        if queue_size < 1:
            raise ValueError(f"queue size must be at least 1, got {queue_size}")
        ctx = multiprocessing.get_context("spawn")
        self.data = ctx.Queue(maxsize=queue_size)
        self.results = ctx.Queue()
        self.stop_event = ctx.Event()
        self.process = ctx.Process(target=reader_main, args=(spec, seconds, self.data, self.results, self.stop_event),
                                   name="magfg-live-reader", daemon=True)
        self.ended = False
        self.died = None  # why the process ended without its end marker, if it did

    def __enter__(self):
        self.process.start()
        return self

    def __exit__(self, *exc):
        self.close()

    def _died(self):
        """Error text if the process is gone without its end marker (crashed or killed), else None."""
        if self.ended or self.process.is_alive():
            return None
        self.ended = True
        return f"the reader process exited unexpectedly (exit code {self.process.exitcode})"

    def wait_ready(self, timeout=READY_TIMEOUT_S):
        """Run time origin t0 (monotonic s); RuntimeError with the reader's reason if it could not start."""
        deadline = time.monotonic() + timeout
        while (message := self.get(timeout=0.1)) is None:
            if (error := self._died()) is not None:
                raise RuntimeError(error)
            if time.monotonic() > deadline:
                raise RuntimeError(f"the reader process did not start within {timeout:g} s")
        if isinstance(message, Ready):
            return message.t0
        report = self.finish()
        raise RuntimeError(report.error or "the reader process stopped before its sensors were ready")

    def get(self, timeout):
        """The next message, or None if there is none within ``timeout`` s (0: do not wait).

        If the process died without its end marker, ``died`` holds why and ``ended`` is set.
        """
        try:
            message = self.data.get(timeout=timeout) if timeout > 0 else self.data.get_nowait()
        except queue.Empty:
            if self.died is None:
                self.died = self._died()
            return None
        if isinstance(message, End):
            self.ended = True
        return message

    def stop(self):
        self.stop_event.set()

    def finish(self, timeout=FINISH_TIMEOUT_S):
        """The ``ReaderReport``, once the reader has ended; joins the process."""
        try:
            report = self.results.get(timeout=timeout)
        except queue.Empty:
            raise RuntimeError(f"the reader process sent no report within {timeout:g} s") from None
        self.process.join(timeout=timeout)
        return report

    def close(self):
        """Stop the process (politely, then by force) and release the queues; safe to call twice."""
        self.stop_event.set()
        if self.process.pid is None:  # never started
            return self._close_queues()
        deadline = time.monotonic() + 5.0
        while self.process.is_alive() and not self.ended and time.monotonic() < deadline:
            self.get(timeout=0.05)  # drain, so the reader can deliver its end marker and exit
        self.process.join(timeout=max(0.0, deadline - time.monotonic()))
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout=2.0)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(timeout=2.0)
        self._close_queues()

    def _close_queues(self):
        for q in (self.data, self.results):
            q.close()
            q.cancel_join_thread()
