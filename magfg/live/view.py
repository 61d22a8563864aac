"""The live terminal view on stderr: one status line, refreshed in place on a TTY, else printed every second.

It shows run time, estimator status, the latest pose (position mm, world frame; quaternion
w, x, y, z world from sensor), its uncertainty (σ position mm and σ rotation deg: the
largest standard deviation over directions, from the estimate's covariance), the sensor's
speed (mm/s, from the latest ``ok`` estimates, ``speed``), the rate of
samples reaching the estimator, the readings dropped so far, the estimates that are not
``ok`` by quality, and the EPM poses dropped as out of line with the clock. Warnings
(solver falling behind, malformed EPM lines, a pose stamped far from the clock) are printed
on their own line at once, with or without the status line.
"""

import shutil
import sys
import time
from dataclasses import dataclass, field

import numpy as np

TTY_INTERVAL_S = 0.2
LINE_INTERVAL_S = 1.0
SPEED_BASELINE_S = 1.0  # s between the ok estimates the speed is measured over (at least)


@dataclass
class ViewState:
    """What the pipeline shows; times in run-time s."""

    t: float
    status: str  # the estimator's, e.g. "searching", "tracking"; "" if it has none
    estimate: object  # latest magfg.core.estimate.Estimate or None
    samples: int  # samples given to the estimator so far
    dropped: int  # readings dropped so far, all reasons
    overflowed: int  # of which: queue overflows
    qualities: dict = field(default_factory=dict)  # quality -> estimates so far (core.estimate.quality_counts)
    out_of_line: int = 0  # EPM poses dropped as stamped far out of line with the clock
    speed: float | None = None  # m/s, world frame (``speed``); None before two ok estimates


def speed(estimates, baseline=SPEED_BASELINE_S):
    """m/s: distance over time from the latest ``ok`` estimate back to the latest ok one at least
    ``baseline`` s before it (or the earliest ok one); None with fewer than two ok estimates."""
    ok = (e for e in reversed(estimates) if e.quality == "ok")
    newest = next(ok, None)
    if newest is None:
        return None
    older = None
    for e in ok:
        if e.t < newest.t:
            older = e
        if newest.t - e.t >= baseline:
            break
    if older is None:
        return None
    return float(np.linalg.norm(np.asarray(newest.position) - older.position) / (newest.t - older.t))


def sigmas(covariance):
    """(σ rotation rad, σ position m): square roots of the largest eigenvalues of the [ω, v] blocks."""
    cov = np.asarray(covariance)
    return (float(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3]).max(), 0.0))),
            float(np.sqrt(max(np.linalg.eigvalsh(cov[3:, 3:]).max(), 0.0))))


def format_state(state, rate):
    """One status line, most important first (a narrow terminal cuts the end)."""
    parts = [f"t {state.t:.1f} s"]
    if state.status:
        parts.append(state.status)
    e = state.estimate
    if e is None:
        parts.append("no estimate yet")
    else:
        parts.append("p [" + " ".join(f"{1e3 * v:.2f}" for v in e.position) + "] mm")
        if e.covariance is not None:
            s_rot, s_pos = sigmas(e.covariance)
            parts.append(f"σp {1e3 * s_pos:.3f} mm σθ {np.degrees(s_rot):.3f}°")
    if state.speed is not None:
        parts.append(f"v {1e3 * state.speed:.1f} mm/s")
    parts.append(f"{rate:.1f} Hz")
    parts.append(f"dropped {state.dropped}" + (f" ({state.overflowed} queue overflow)" if state.overflowed else ""))
    not_ok = [f"{n} {q}" for q, n in state.qualities.items() if n and q != "ok"]
    if not_ok:
        parts.append(f"estimates {state.qualities.get('ok', 0)} ok, " + ", ".join(not_ok))
    if state.out_of_line:
        parts.append(f"EPM clock: {state.out_of_line} poses out of line")
    if e is not None:
        parts.append("q [" + " ".join(f"{v:+.4f}" for v in e.quaternion_wxyz) + "]")
    return "  ".join(parts)


class LiveView:
    """Writes ``ViewState`` lines (if ``status``) and warnings to ``stream`` (stderr by default)."""

    def __init__(self, stream=None, status=True, clock=time.monotonic):
        self.stream = stream or sys.stderr
        self.status = status
        self.tty = status and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.interval = TTY_INTERVAL_S if self.tty else LINE_INTERVAL_S
        self._clock = clock
        self._last = None  # (clock, samples) at the last line
        self._rate = 0.0  # samples/s over the last interval
        self._open_line = False

    def update(self, state, force=False):
        if not self.status:
            return
        now = self._clock()
        if self._last is None:
            self._last = (now, state.samples)
            return
        elapsed = now - self._last[0]
        if elapsed < self.interval and not force:
            return
        if elapsed >= self.interval / 2:  # a forced line right after another keeps the last rate
            self._rate = (state.samples - self._last[1]) / elapsed
            self._last = (now, state.samples)
        line = format_state(state, self._rate)
        if self.tty:  # one row, or the carriage return cannot rewrite it
            self.stream.write("\r\x1b[K" + line[: shutil.get_terminal_size().columns - 1])
            self._open_line = True
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def warn(self, text):
        if self._open_line:
            self.stream.write("\r\x1b[K")
        self.stream.write(text + "\n")
        self.stream.flush()

    def close(self):
        if self._open_line:
            self.stream.write("\n")
            self.stream.flush()
            self._open_line = False
