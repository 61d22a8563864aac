"""The sensor reader on a simulated clock, in the main process: deterministic live runs.

``SimulatedReader`` has the interface of ``reader.ReaderProcess`` (``wait_ready``, ``get``,
``stop``, ``finish``, ``ended``, ``died``) and runs the same reading loop and bookkeeping
(``reader.ReaderTally``), as a discrete-event simulation of the two processes: the reader
runs on its own ``SimClock`` (advanced by the drivers' polls and sleeps and the 50 Hz
schedule), the consumer on the shared ``clock`` (advanced by its waits and by whatever its
estimator or tests charge to it). A reading reaches the bounded queue at the reader time
it was taken; the consumer sees it once its own clock has reached that time. Queue
overflow, stuck waits and pairing thus happen exactly as in real time, but identically
on every run and every machine, and as fast as the computation allows.
"""

import queue
from collections import deque

import numpy as np

from magfg.emulation import SimClock
from magfg.live.reader import ReaderReport, ReaderTally
from magfg.live.readings import End
from magfg.drivers import SensorError


class _Flag:
    """threading.Event's is_set / set, for the simulated reader's stop request."""

    def __init__(self):
        self._set = False

    def set(self):
        self._set = True

    def is_set(self):
        return self._set


class _BoundedQueue(deque):
    def __init__(self, size):
        super().__init__()
        self.size = size

    def put_nowait(self, item):
        if len(self) >= self.size:
            raise queue.Full
        self.append(item)


class SimulatedReader:
    """``spec`` (a sensor set) read on a simulated clock; ``clock`` is the consumer's ``SimClock``."""

    def __init__(self, spec, clock, seconds=None, queue_size=256):
        if queue_size < 1:
            raise ValueError(f"queue size must be at least 1, got {queue_size}")
        self.spec, self.clock, self.seconds = spec, clock, seconds
        self.reader_clock = SimClock(clock())
        self.data = _BoundedQueue(queue_size)
        self.stop_event = _Flag()
        self.report = ReaderReport()
        self.ended = False
        self.died = None
        self._events = None
        self._next = None  # (reader time, stream, outcome) taken but not yet at the consumer's time

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def wait_ready(self):
        try:
            self._sensors = self.spec.open(clock=self.reader_clock)
        except (SensorError, OSError, ValueError) as exc:
            raise RuntimeError(str(exc)) from None
        t0 = self.reader_clock()
        self._sensors.start(t0)
        self.clock.sleep(t0 - self.clock())
        t_end = np.inf if self.seconds is None else t0 + self.seconds
        self._events = self._sensors.readings(t_end, self.stop_event)
        self._tally = ReaderTally(self.report)
        return t0

    def _peek(self):
        """The next reading's reader time, taking it from the sensors if needed; None once they ended."""
        if self._next is None and self._events is not None:
            try:
                stream, outcome = next(self._events)
                self._next = (self.reader_clock(), stream, outcome)
            except StopIteration:
                self._end()
            except (SensorError, OSError, ValueError) as exc:
                self.report.error = str(exc)
                self._end()
        return None if self._next is None else self._next[0]

    def _end(self):
        self._events = None
        self.report.faults, self.report.injected = self._sensors.faults(), self._sensors.injected()
        self._sensors.close()
        self.data.append(End())

    def _deliver(self):
        """Queue every reading taken by the consumer's current time."""
        while (t := self._peek()) is not None and t <= self.clock():
            _, stream, outcome = self._next
            self._next = None
            if not self._tally.take(stream, outcome, self.data.put_nowait):
                self._end()

    def get(self, timeout):
        """The next message, advancing the consumer's clock by at most ``timeout`` s to wait for it."""
        self._deliver()
        if not self.data and timeout > 0:
            t = self._peek()
            wake = self.clock() + timeout if t is None else min(self.clock() + timeout, t)
            self.clock.sleep(wake - self.clock())
            self._deliver()
        if not self.data:
            return None
        message = self.data.popleft()
        if isinstance(message, End):
            self.ended = True
        return message

    def stop(self):
        self.stop_event.set()

    def finish(self):
        while not self.ended:
            self.get(timeout=1.0)
        return self.report

    def close(self):
        self.stop_event.set()
        if self._events is not None:
            self._events.close()
            self._end()
