"""Errors of an estimate sequence against a recording's truth, in the paper's terms."""

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from magfg.core.metrics import CONVERGED_STEPS, angle_error_deg, convergence_step, position_error, trace_error, within_tolerance


@dataclass
class Evaluation:
    """Per-estimate errors and the paper's convergence verdict."""

    t: np.ndarray  # (K,) s
    position_error: np.ndarray  # (K,) m
    trace_error: np.ndarray  # (K,)
    angle_error_deg: np.ndarray  # (K,)
    converged_step: int  # k (1-based) of the paper's criterion, −1 if never
    settled_step: int  # first k from which every estimate is within tolerance, −1 if the last is not
    samples_until: np.ndarray  # (K,) samples of the recording up to and including each estimate

    @property
    def converged(self):
        return self.converged_step > 0

    @property
    def configurations_to_converge(self):
        """The paper's speed n·k: EPM configurations (samples) until convergence, None if never."""
        return int(self.samples_until[self.converged_step - 1]) if self.converged else None

    def summary_lines(self):
        lines = [
            f"final position error  {1e3 * self.position_error[-1]:.3f} mm",
            f"final orientation error  {self.angle_error_deg[-1]:.3f} deg (tr(I - R^T R) = {self.trace_error[-1]:.2e})",
        ]
        if self.converged:
            lines.append(
                f"converged (paper's criterion) at step k = {self.converged_step}, "
                f"n*k = {self.configurations_to_converge} EPM configurations, t = {self.t[self.converged_step - 1]:.2f} s"
            )
        else:
            lines.append(f"not converged by the paper's criterion ({CONVERGED_STEPS} consecutive steps in tolerance) "
                         f"within {len(self.t)} steps")
        if self.settled_step > 0:
            lines.append(f"within tolerance from step k = {self.settled_step} (t = {self.t[self.settled_step - 1]:.2f} s, "
                         f"{self.samples_until[self.settled_step - 1]} configurations) to the end")
        return lines


def _settled_step(ok):
    """First step k (1-based) from which ``ok`` holds to the end; −1 if the last step fails."""
    if not ok[-1]:
        return -1
    failures = np.flatnonzero(~ok)
    return int(failures[-1]) + 2 if len(failures) else 1


def truth_at(recording, times):
    """Truth rotation (K, 3, 3) and position (K, 3) at sample times ``times`` (exact matches)."""
    index = np.searchsorted(recording.t, times)
    index = np.clip(index, 0, recording.n_samples - 1)
    rotation = Rotation.from_quat(recording.truth_orientation[index], scalar_first=True).as_matrix()
    return rotation, recording.truth_position[index]


def evaluate(recording, estimates):
    """Compare estimates with the recording's truth; requires truth and ≥ 1 estimate."""
    if not recording.has_truth:
        raise ValueError("the recording has no truth/position and truth/orientation to evaluate against")
    if not estimates:
        raise ValueError("no estimates to evaluate (the recording is shorter than one block?)")
    t = np.array([e.t for e in estimates])
    R_est = np.array([e.rotation for e in estimates])
    p_est = np.array([e.position for e in estimates])
    R_true, p_true = truth_at(recording, t)
    ok = within_tolerance(p_true, p_est, R_true, R_est)
    return Evaluation(
        t=t,
        position_error=position_error(p_true, p_est),
        trace_error=trace_error(R_true, R_est),
        angle_error_deg=angle_error_deg(R_true, R_est),
        converged_step=int(convergence_step(ok)),
        settled_step=_settled_step(ok),
        samples_until=np.searchsorted(recording.t, t, side="right"),
    )
