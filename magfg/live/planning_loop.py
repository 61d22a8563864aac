"""``magfg live --plan``: the planner's targets drive the arms while the estimator runs.

``SharedPath`` holds the emulated arms' path (N, m, 3) positions and axes in shared memory, so the
planner in the main process writes ahead what the emulated physics in the reader process reads (and
the emulated EPM source releases). ``LivePlanner`` is an ``on_estimate`` hook: when the estimate of
the block ending at sample i arrives, it plans the block that starts one block later (samples
i + n + 1 …, after the block the arms are already committed to, so a plan is never late for its
own samples), from the arms' state there and the estimate's posterior (or prior pose hypotheses
while there is no `ok` estimate), writes it into the path and, with ``TargetSender``, sends each
planned pose as a JSON line in the EPM pose-stream format of docs/live.md (t on the host's
monotonic clock) to a UDP socket, for real arms to follow.
"""

import socket
import time
from multiprocessing import shared_memory

import numpy as np

from magfg.core.estimate import OK
from magfg.live.pose_stream import format_pose_line
from magfg.live.readings import EpmPose
from magfg.planning import ArmState, BlockPlanner, PlannerSettings
from magfg.planning.planner import prior_hypotheses

LIVE_CANDIDATES = 512  # per block: ~30 ms on one core, well inside the block's 0.4 s
PRIOR_HYPOTHESES = 8


class SharedPath:
    """EPM positions and axes (N, m, 3), world, in one shared-memory block; picklable by name (spawn)."""

    def __init__(self, position, axis):
        position, axis = np.asarray(position, dtype=float), np.asarray(axis, dtype=float)
        self.shape = position.shape
        self._memory = shared_memory.SharedMemory(create=True, size=2 * position.nbytes)
        self._owner = True
        self._views()
        self.position[:], self.axis[:] = position, axis

    def _views(self):
        both = np.ndarray((2,) + self.shape, dtype=float, buffer=self._memory.buf)
        self.position, self.axis = both[0], both[1]

    def __getstate__(self):
        return {"name": self._memory.name, "shape": self.shape}

    def __setstate__(self, state):
        self.shape = tuple(state["shape"])
        # A spawned reader shares its parent's resource tracker; the creating process owns and unlinks the block.
        self._memory = shared_memory.SharedMemory(name=state["name"])
        self._owner = False
        self._views()

    def close(self):
        self.position = self.axis = None
        self._memory.close()
        if self._owner:
            self._memory.unlink()


class TargetSender:
    """Planned EPM poses as JSON lines (docs/live.md pose stream) to ``host:port`` over UDP."""

    def __init__(self, port, host="127.0.0.1"):
        self.address = (host, int(port))
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent = 0

    def send(self, times, position, axis):
        """One line per pose: times (n,) monotonic s, position (n, m, 3) m, axis (n, m, 3), world."""
        for t, p, a in zip(times, position, axis):
            self.socket.sendto(format_pose_line(EpmPose(float(t), p, a)).encode(), self.address)
            self.sent += 1

    def close(self):
        self.socket.close()


class LocalPath:
    """A path buffer (N, m, 3) for real arms: what they were seen to do (``observe``), then what was planned."""

    def __init__(self, n_samples, n_epms):
        self.position, self.axis = np.full((n_samples, n_epms, 3), np.nan), np.full((n_samples, n_epms, 3), np.nan)

    def close(self):
        pass


class LivePlanner:
    """Plans the path ``path`` (a ``SharedPath`` or ``LocalPath``, times ``path_t`` (N,) run-time s) block by
    block from the estimates (see the module docstring). ``lookahead`` blocks are left committed between
    an estimate and the plan (1 for the emulated arms; 0 for real arms, planned from their observed poses).
    ``t0()`` gives the run's monotonic time 0 for the targets sent (None: the monotonic clock at the first
    observed sample less its run time)."""

    def __init__(self, rig, n_epms, block, path, path_t, rng, sender=None, t0=None, lookahead=1,
                 candidates=LIVE_CANDIDATES):
        self.rig, self.path, self.path_t, self.rng = rig, path, np.asarray(path_t, dtype=float), rng
        self.planner = BlockPlanner(rig, n_epms, block, PlannerSettings(candidates=candidates))
        self.sender, self.t0, self.lookahead = sender, t0, int(lookahead)
        self.planned_until = 0  # first sample not yet planned
        self.blocks = 0
        self._observed_t0 = None

    def observe(self, sample):
        """An ``on_sample`` hook: the arms' reported pose, kept where nothing is planned (real arms)."""
        if self._observed_t0 is None:
            self._observed_t0 = time.monotonic() - sample.t
        i = int(np.searchsorted(self.path_t, sample.t))
        if self.planned_until <= i < len(self.path_t):
            self.path.position[i], self.path.axis[i] = sample.epm_position, sample.epm_axis

    def _hypotheses(self, estimate):
        if estimate.quality == OK and np.all(np.isfinite(estimate.covariance)):
            information = np.linalg.inv(estimate.covariance + 1e-12 * np.eye(6))
            return estimate.rotation[None], estimate.position[None], information[None]
        rotation, position, information = prior_hypotheses(self.rig, PRIOR_HYPOTHESES, self.rng)
        rotation[0], position[0] = estimate.rotation, estimate.position
        return rotation, position, information

    def __call__(self, estimate):
        n = self.planner.block
        last = int(np.searchsorted(self.path_t, estimate.t))  # the estimate's last sample
        start = max(self.planned_until, last + self.lookahead * n + 1)
        if start < 2 or start + n > len(self.path_t) or not np.all(np.isfinite(self.path.position[start - 2:start])):
            return
        state = ArmState.from_path(self.planner.limits, self.path.position[start - 2:start],
                                   self.path.axis[start - 2:start], 1.0 / self.rig.rate)
        plan = self.planner.plan(state, *self._hypotheses(estimate), self.rng)
        self.path.position[start:start + n], self.path.axis[start:start + n] = plan.epm_position, plan.epm_axis
        self.planned_until = start + n
        self.blocks += 1
        t0 = self.t0() if self.t0 is not None else self._observed_t0
        if self.sender is not None and t0 is not None:
            self.sender.send(t0 + self.path_t[start:start + n], plan.epm_position, plan.epm_axis)
