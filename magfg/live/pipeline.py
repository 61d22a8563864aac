"""The live pipeline: reader process → pairing by time → online estimator, with a view and a full account.

``run_pipeline`` starts the reader process (``reader``), takes EPM poses from a source
(``epm_sources``), pairs readings by time (``pairing``), pushes each sample to the
estimator (``magfg.core.sample.OnlineEstimator``) as soon as it is decided, and returns the
estimates with the time each became available, the paired samples, and the account of
every reading by stream. Run time is seconds since the reader was ready (t0, monotonic).
``on_sample`` and ``on_estimate`` receive each sample and estimate as it is made (the
command writes them to disk incrementally). A stop request (``stopping.StopRequests``,
Ctrl-C) stops the reader; the readings in flight are still settled and counted, however
many requests follow. With ``clock`` (a ``magfg.emulation.SimClock``) the run is a
deterministic simulation (``sim_reader``) instead of real time.
"""

import copy
import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from magfg.core.estimate import quality_counts
from magfg.core.sample import SampleAccount
from magfg.live.account import StreamAccount, chain
from magfg.live.pairing import Pairer
from magfg.live.reader import ReaderProcess, ReaderReport
from magfg.live.readings import EPM, IMU, MAGNETOMETER, Delivery
from magfg.live.sim_reader import SimulatedReader
from magfg.live.stopping import StopRequests
from magfg.live.view import LiveView, ViewState, speed

POLL_S = 0.002  # s, longest wait for a reading before the EPM source and pairer are polled again
WARNING_INTERVAL_S = 1.0
MAX_LINE_WARNINGS = 5
NO_POSE_WARNING_S = 2.0  # s of run time without any EPM pose before the view says so
INCOMPLETE_BLOCK = "incomplete final block (run ended)"
ACCEL_SATURATED = "accelerometer saturated (gravity not used)"


@dataclass
class LiveResult:
    """Everything a live run produced and the account of its readings."""

    t0: float  # monotonic s of run time 0
    samples: list  # magfg.core.sample.Sample, run-time s, in time order
    estimates: list  # magfg.core.estimate.Estimate
    available: np.ndarray  # (K,) run-time s at which each estimate was returned
    stages: dict  # stream -> {stage name: StreamAccount}
    estimator_account: SampleAccount  # the estimator's own account, at its last complete block
    faults: dict  # chip -> {kind: count}, drivers' FaultCounters
    injected: dict | None  # chip -> {kind: count}, emulators' tallies
    reader_error: str | None
    epm_problems: list = field(default_factory=list)
    interrupted: bool = False
    stop_requests: int = 0  # Ctrl-C / SIGTERM received

    @property
    def latencies(self):
        """(K,) s from each estimate's last reading to the estimate being available."""
        return self.available - np.array([e.t for e in self.estimates])

    @property
    def accounts(self):
        return {stream: chain(stages) for stream, stages in self.stages.items()}

    @property
    def total(self):
        total = StreamAccount()
        for account in self.accounts.values():
            total.read += account.read
            total.used += account.used
            total.dropped.update(account.dropped)
        return total

    @property
    def balanced(self):
        return all(a.balanced and not a.mismatches for a in self.accounts.values())


class _EstimatorStage:
    """Pushes samples to the estimator; accounts for them at the estimator's block boundaries."""

    def __init__(self, estimator):
        self.estimator = estimator
        self.block = getattr(estimator, "block", 1)
        self.pushed = 0
        self.accel_saturated = []
        self.snapshot = copy.deepcopy(estimator.account)

    def push(self, sample):
        estimate = self.estimator.push(sample)
        self.pushed += 1
        self.accel_saturated.append(sample.accel_saturated)
        if self.pushed % self.block == 0:  # every estimator's account is complete here
            self.snapshot = copy.deepcopy(self.estimator.account)
        return estimate

    @property
    def status(self):
        status = getattr(self.estimator, "status", None)
        if status is None:
            status = "diverged" if getattr(self.estimator, "diverged", False) else ""
        return status

    def accounts(self):
        """(magnetometer, IMU) accounts of the samples pushed: the estimator's verdicts and the incomplete tail."""
        tail = self.pushed % self.block
        completed = self.pushed - tail
        mag = StreamAccount(read=self.pushed, used=self.snapshot.used)
        for reason, n in self.snapshot.dropped.items():
            mag.drop(f"estimator: {reason}", n)
        mag.drop(INCOMPLETE_BLOCK, tail)
        saturated = int(np.count_nonzero(self.accel_saturated[:completed]))
        imu = StreamAccount(read=self.pushed, used=completed - saturated)
        imu.drop(ACCEL_SATURATED, saturated)
        imu.drop(INCOMPLETE_BLOCK, tail)
        return mag, imu


class _Consumer:
    """The main-process loop: messages in, samples to the estimator, the view refreshed."""

    def __init__(self, reader, epm_source, estimator, pairing, calibration, view, t0, clock, stop, sinks):
        self.reader, self.epm_source, self.view, self.t0 = reader, epm_source, view, t0
        self.clock, self.stop, (self.on_sample, self.on_estimate) = clock, stop, sinks
        self.calibration = calibration
        self.pairer = Pairer(pairing)
        self.stage = _EstimatorStage(estimator)
        self.estimates, self.available, self.samples = [], [], []
        self.failed = self.overflowed = 0
        self.out_of_line = 0
        self.stops_seen = 0
        self._warned_overflow = (0, -np.inf)  # (count, clock) at the last overflow warning
        self._line_warnings = 0
        self._clock_warnings = 0
        self._warned_source_end = False
        self._warned_no_pose = False

    def now(self):
        return self.clock() - self.t0

    def run_until_end(self):
        while not self.reader.ended:
            self._check_stop()
            self._poll_epm()
            message = self.reader.get(timeout=POLL_S)
            while message is not None:
                self._handle(message)
                message = None if self.reader.ended else self.reader.get(timeout=0)
            self._push(self.pairer.pop_ready(self.now()))
            self._show()

    def _check_stop(self):
        while self.stops_seen < self.stop.count:
            if self.stops_seen == 0:
                self.view.warn("interrupted: stopping the reader; settling the readings in flight, then writing")
                self.reader.stop()
            else:
                self.view.warn("already stopping: the readings in flight are settled, then everything collected is written")
            self.stops_seen += 1

    def finish(self):
        self._poll_epm()
        self._push(self.pairer.flush())
        self._show(force=True)

    def _poll_epm(self):
        for pose in self.epm_source.poll(self.clock()):
            pose = pose.shifted(-self.t0)
            if not self.pairer.add_epm(pose, self.now()):
                self._warn_out_of_line(pose)
        problems = self.epm_source.problems
        while self._line_warnings < min(len(problems), MAX_LINE_WARNINGS):
            self.view.warn(f"EPM pose stream: {problems[self._line_warnings]}")
            self._line_warnings += 1
            if self._line_warnings == MAX_LINE_WARNINGS:
                self.view.warn("EPM pose stream: further malformed lines are only counted")
        if not self._warned_no_pose and self.epm_source.account.read == 0 and self.now() > NO_POSE_WARNING_S:
            self._warned_no_pose = True
            self.view.warn(f"no EPM pose from {self.epm_source.description} in the first {NO_POSE_WARNING_S:g} s: "
                           "readings stay unpaired until poses arrive")
        if self.epm_source.finished and not self._warned_source_end:
            self._warned_source_end = True
            self.view.warn(f"EPM pose source {self.epm_source.description} ended at t = {self.now():.2f} s")

    def _warn_out_of_line(self, pose):
        self.out_of_line += 1
        if self._clock_warnings < MAX_LINE_WARNINGS:
            self._clock_warnings += 1
            self.view.warn(f"EPM pose stamped t = {pose.t:.3f} s arrived at t = {self.now():.3f} s: "
                           f"{pose.t - self.now():+.3g} s out of line with the clock, dropped "
                           "(is the sender on CLOCK_MONOTONIC?)"
                           + ("; further ones are only counted" if self._clock_warnings == MAX_LINE_WARNINGS else ""))

    def _handle(self, message):
        if not isinstance(message, Delivery):
            return
        self.failed, self.overflowed = message.failed, message.overflowed
        reading = dataclasses.replace(message.reading, t=message.reading.t - self.t0)
        if message.stream == MAGNETOMETER:
            if self.calibration is not None:
                reading = dataclasses.replace(reading, field_T=self.calibration.apply_mag(reading.field_T))
            self.pairer.add_mag(reading)
        else:
            if self.calibration is not None:
                reading = dataclasses.replace(reading, accel_mps2=self.calibration.apply_accel(reading.accel_mps2))
            self.pairer.add_imu(reading)

    def _push(self, samples):
        for sample in samples:
            self.samples.append(sample)
            self.on_sample(sample)
            estimate = self.stage.push(sample)
            if estimate is not None:
                self.estimates.append(estimate)
                self.available.append(self.now())
                self.on_estimate(estimate)

    def _show(self, force=False):
        count, when = self._warned_overflow
        if self.overflowed > count and self.clock() - when >= WARNING_INTERVAL_S:
            self.view.warn(f"solver falling behind: {self.overflowed} readings dropped so far because the queue was full")
            self._warned_overflow = (self.overflowed, self.clock())
        dropped = self.failed + self.overflowed + self.stage.snapshot.dropped_total
        dropped += sum(a.dropped_total for s, a in self.pairer.accounts.items() if s != EPM)
        self.view.update(ViewState(t=self.now(), status=self.stage.status,
                                   estimate=self.estimates[-1] if self.estimates else None,
                                   samples=self.stage.pushed, dropped=dropped, overflowed=self.overflowed,
                                   qualities=quality_counts(self.estimates), out_of_line=self.out_of_line,
                                   speed=speed(self.estimates)), force=force)


def _ignore(_):
    pass


def run_pipeline(sensors, epm_source, estimator, *, seconds=None, queue_size=256, pairing=None,
                 calibration=None, view=None, clock=None, stop=None, on_sample=_ignore, on_estimate=_ignore):
    """Run live until ``seconds`` of readings (None: until the sensors end or a stop request); a ``LiveResult``.

    sensors: a reader spec (``reader.HardwareSensors``, ``EmulatedSensors``, ``ReplayedSensors``).
    epm_source: an ``epm_sources`` source (closed at the end). clock: None for real time
    (a reader process), or a ``SimClock`` for a deterministic simulated run. stop: a
    ``StopRequests`` (Ctrl-C without one raises KeyboardInterrupt, taken as a request).
    Raises RuntimeError if the reader cannot start (e.g. no sensor answers), with its reason.
    """
    view = view or LiveView(status=False)
    stop = stop or StopRequests()
    if clock is None:
        reader, now = ReaderProcess(sensors, seconds=seconds, queue_size=queue_size), time.monotonic
    else:
        reader, now = SimulatedReader(sensors, clock, seconds=seconds, queue_size=queue_size), clock
    with reader, epm_source:
        t0 = reader.wait_ready()
        epm_source.start(t0)
        consumer = _Consumer(reader, epm_source, estimator, pairing, calibration, view, t0, now, stop,
                             (on_sample, on_estimate))
        while True:
            try:
                consumer.run_until_end()
                break
            except KeyboardInterrupt:  # no signal handler installed: the same as a stop request
                stop.request()
        consumer.finish()
        view.close()
        report = ReaderReport(error=reader.died) if reader.died else reader.finish()
    mag, imu = consumer.stage.accounts()
    stages = {
        MAGNETOMETER: {"reader": report.accounts[MAGNETOMETER], "pairing": consumer.pairer.accounts[MAGNETOMETER],
                       "estimator": mag},
        IMU: {"reader": report.accounts[IMU], "pairing": consumer.pairer.accounts[IMU], "estimator": imu},
        EPM: {"source": epm_source.account, "pairing": consumer.pairer.accounts[EPM]},
    }
    return LiveResult(t0=t0, samples=consumer.samples, estimates=consumer.estimates,
                      available=np.array(consumer.available), stages=stages,
                      estimator_account=consumer.stage.snapshot, faults=report.faults, injected=report.injected,
                      reader_error=report.error, epm_problems=list(epm_source.problems),
                      interrupted=stop.count > 0, stop_requests=stop.count)
