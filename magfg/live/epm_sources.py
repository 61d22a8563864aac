"""Where EPM poses come from: a schedule (simulated paths, a recording) or a line stream (stdin, UDP).

Every source has ``start(t0)`` (run time 0 is monotonic t0), ``poll(now) -> list[EpmPose]``
(never blocks; ``now`` monotonic s), ``finished``, ``account`` (a ``StreamAccount``: lines
or scheduled poses read, malformed lines dropped by reason), ``problems`` (the first few
malformed lines, in words) and ``close()``. Stream sources take the sender's timestamps; scheduled sources release each
pose once the clock reaches its time. Sources are context managers.
"""

import errno
import os
import select
import socket

import numpy as np

from magfg.live.account import StreamAccount
from magfg.live.pose_stream import LineSplitter, PoseLineError, parse_pose_line
from magfg.live.readings import EpmPose, replay_times

MAX_PROBLEMS_KEPT = 20
READ_CHUNK = 65536
MAX_DATAGRAM = 65507  # bytes, largest UDP payload over IPv4


class _Source:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        pass


class ScheduledEpmSource(_Source):
    """Poses known in advance: position (N, m, 3) m and axis (N, m, 3), world frame, released at
    the monotonic times ``schedule(t0)`` (N,) s once ``start(t0)`` has been called."""

    def __init__(self, schedule, position, axis, description):
        self.schedule = schedule
        self.position = np.asarray(position, dtype=float)
        self.axis = np.asarray(axis, dtype=float)
        self.description = description
        self.account = StreamAccount()
        self.problems = []
        self.times = None
        self._next = 0

    def start(self, t0):
        self.times = np.asarray(self.schedule(t0), dtype=float)

    @property
    def finished(self):
        return self.times is not None and self._next >= len(self.times)

    def poll(self, now):
        if self.times is None:
            return []
        end = int(np.searchsorted(self.times, now, side="right"))
        poses = [EpmPose(float(self.times[i]), self.position[i].copy(), self.axis[i].copy()) for i in range(self._next, end)]
        self._next = max(self._next, end)
        self.account.read += len(poses)
        return poses


def simulated_source(emulated):
    """The EPM paths of an ``emulated.EmulatedRig``, pose k released at t0 + path_t[k] (a planned path as the
    planner has written it by then)."""
    path_t = emulated.path_t
    return ScheduledEpmSource(lambda t0: t0 + path_t, *emulated.path(), "simulator")


def recording_source(recording, name="recording"):
    """A recording's epm/position and epm/axis, replayed at ``readings.replay_times``."""
    return ScheduledEpmSource(lambda t0: replay_times(recording.t, t0), recording.epm_position,
                              recording.epm_axis, name)


class LineSource(_Source):
    """Shared parsing and counting of line-based sources."""

    def __init__(self, n_epms, description):
        self.n_epms = n_epms
        self.description = description
        self.account = StreamAccount()
        self.problems = []
        self.finished = False
        self._lines = 0

    def start(self, t0):
        pass  # the sender stamps its poses

    def _parse(self, lines):
        poses = []
        for line in lines:
            self._lines += 1
            self.account.read += 1
            try:
                poses.append(parse_pose_line(line, self.n_epms))
            except PoseLineError as exc:
                self.account.drop(f"malformed: {exc.kind}")
                if len(self.problems) < MAX_PROBLEMS_KEPT:
                    self.problems.append(f"{self.description} line {self._lines}: {exc}")
        return poses


class FileLineSource(LineSource):
    """JSON lines read from a file descriptor (stdin by default); EOF finishes the source."""

    def __init__(self, n_epms, fd=0, description="stdin"):
        super().__init__(n_epms, description)
        self.fd = fd
        self._splitter = LineSplitter()

    def poll(self, now):
        lines = []
        while not self.finished and select.select([self.fd], [], [], 0)[0]:
            chunk = os.read(self.fd, READ_CHUNK)
            if not chunk:
                self.finished = True
                lines += self._splitter.finish()
                break
            lines += self._splitter.feed(chunk)
        return self._parse(lines)


class UdpLineSource(LineSource):
    """JSON lines in UDP datagrams to 127.0.0.1:``port`` (one or more lines each; 0 picks a free port)."""

    def __init__(self, n_epms, port):
        super().__init__(n_epms, f"udp:{port}")
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._socket.bind(("127.0.0.1", port))
        except OSError as exc:
            self._socket.close()
            raise OSError(exc.errno, f"cannot listen for EPM poses on UDP 127.0.0.1:{port}: {exc.strerror}") from None
        self._socket.setblocking(False)
        self.port = self._socket.getsockname()[1]
        self.description = f"udp:{self.port}"

    def poll(self, now):
        lines = []
        while True:
            try:
                datagram = self._socket.recv(MAX_DATAGRAM)
            except BlockingIOError:
                break
            except OSError as exc:
                if exc.errno == errno.EINTR:
                    continue
                raise
            splitter = LineSplitter()
            lines += splitter.feed(datagram) + splitter.finish()
        return self._parse(lines)

    def close(self):
        self._socket.close()


def parse_source_spec(text):
    """("stdin", None) | ("udp", port) | ("recording", path) from ``--epm-source``; ValueError naming the problem."""
    kind, _, value = text.partition(":")
    if kind == "stdin" and not value:
        return "stdin", None
    if kind == "udp":
        if not value.isdigit() or not 1 <= int(value) <= 65535:
            raise ValueError(f"--epm-source udp:PORT needs a port 1..65535, got {text!r}")
        return "udp", int(value)
    if kind == "recording" and value:
        return "recording", value
    raise ValueError(f"--epm-source must be stdin, udp:PORT or recording:FILE, got {text!r}")
