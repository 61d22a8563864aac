"""The rig's fixed unknown errors as one key of the smoother's graph.

The errors of ``magfg.estimators.noise.rig_error_sigmas`` that act on the field (per EPM its
position offset, moment scale and two axis tilts; per Hall axis its gain, misalignment and
offset; the accelerometer bias is the IMU bias key's) are fixed for a recording. A white term
of the field noise cannot describe them: more data does not average them out. Treated as white
noise alone, they let a moving sensor's track drift by 5–12 mm for seconds at a σ near 1 mm, the
IMU chain's velocity and bias following the slowly changing bias of the field's fixes.

Here they are one Vector key θ (one entry per error with a nonzero σ in the budget), with the
budget as its prior, and each block's field rows get the term J_θ θ. J_θ is the rows' derivative
(``rig_sensitivity.rig_error_rows``: point dipole, at the block's predicted pose), frozen when the
block is added. The term is at the σ level, so the derivative's own errors are second order: the
dipole's few % against the cylinder, the millimetres between the block's poses and the guess. The
field noise keeps its white share of the rig errors as well. It stands for what the linear term
leaves out, and on the moving benchmark it measured better than the sensor noise alone, whose
gate then called most early blocks a poor fit. The errors' uncertainty is then in the pose's
marginal covariance, so no consider covariance is added on top.

Only with an exact field model (``[factor_graph] model_relative_error`` 0: the cylinder). The
point dipole's own error (1.4 %) is larger than the rig's and is no rig error, which the key's
linear term would absorb as if it were: with the key the dipole smoother's final error measured
1.24 / 2.08 mm (median / p95, benchmarks/bench_rig_fidelity.py), without it 1.02 / 1.54 mm.

Only for a rig without a ``[calibration]`` (``Rig.calibration``): a calibration removes the
errors it can see, and what remains is its measured residual, white noise with the consider
covariance as before. The budget scaled down to that residual gave the key a prior so much
tighter than the data that GTSAM's elimination reported an indeterminate system. Neither with
self-calibration, whose keys model the offset and moment scales as drifting.

The key lives as long as its graph: every block renews its timestamp (``RigErrorKey.add``), so
the fixed-lag smoother never marginalizes it. Its factors are linear in θ, so it is never
relinearized (``RELINEARIZE_NEVER``).
"""

import gtsam
import numpy as np

from magfg.estimators.noise import rig_error_sigmas
from magfg.estimators.rig_sensitivity import rig_error_rows

KEY_CHARACTER = "r"
RELINEARIZE_NEVER = np.inf  # iSAM2 threshold of θ: its factors are linear in it


def field_error_sigmas(budget, n_epms):
    """σ (6m + 9,) of the errors that act on the field, in ``rig_error_rows``' column order."""
    return rig_error_sigmas(budget, n_epms)[:6 * n_epms + 9]


def field_error_names(n_epms):
    """Names of those errors, in the same order (units: m, 1, rad; 1, rad, T)."""
    epm = [f"epm{j}.{name}" for j in range(n_epms)
           for name in ("position_x", "position_y", "position_z", "moment_scale", "tilt_1", "tilt_2")]
    return epm + [f"hall_{axis}.{name}" for axis in "xyz" for name in ("gain", "misalignment", "offset")]


def estimated_columns(budget, n_epms):
    """Indices, in ``field_error_names``' order, of the errors ``budget`` allows (σ > 0); none for None."""
    if budget is None:
        return np.array([], dtype=int)
    return np.flatnonzero(field_error_sigmas(budget, n_epms) > 0)


class RigErrorKey:
    """The θ key of one graph: created, with its prior, by the first block that uses it."""

    def __init__(self, budget, n_epms, index):
        """budget: the considered ``ErrorBudget``; index: a key index unique to this graph."""
        self.columns = estimated_columns(budget, n_epms)
        self.sigmas = field_error_sigmas(budget, n_epms)[self.columns]
        self.names = [field_error_names(n_epms)[c] for c in self.columns]
        self.key = gtsam.symbol(KEY_CHARACTER, index)
        self.in_graph = False

    @classmethod
    def for_budget(cls, budget, n_epms, index):
        """A key for ``budget``, or None when it considers no error (nothing to estimate)."""
        if not len(estimated_columns(budget, n_epms)):
            return None
        return cls(budget, n_epms, index)

    def add(self, graph, values, stamps, t):
        """Insert θ = 0 with its prior on first use; renew its timestamp to t (s) in any case."""
        if not self.in_graph:
            values.insert(self.key, np.zeros(len(self.columns)))
            graph.add(gtsam.PriorFactorVector(self.key, np.zeros(len(self.columns)),
                                              gtsam.noiseModel.Diagonal.Sigmas(self.sigmas)))
            self.in_graph = True
        stamps[self.key] = t

    def state(self, smoother):
        """{name: (estimate, marginal σ)} of θ in a fixed-lag ``smoother`` that holds the key."""
        value = np.asarray(smoother.calculateEstimateVector(self.key))
        sigma = np.sqrt(np.diag(smoother.marginalCovariance(self.key)))
        return {name: (float(v), float(s)) for name, v, s in zip(self.names, value, sigma)}

    def rows(self, pose, block, epm_moment):
        """J_θ (3k, len(columns)): how the block's k sensor-frame field rows (T) move with θ at
        ``pose`` (a gtsam Pose3, world from sensor)."""
        _, J_errors = rig_error_rows(pose.rotation().matrix(), np.asarray(pose.translation()), block.epm_position,
                                     block.epm_axis, epm_moment)
        return np.ascontiguousarray(J_errors.reshape(-1, J_errors.shape[-1])[:, self.columns])
