"""Global pose initialization with no prior: find T from a window of EPM configurations.

1. Position search. |B| does not depend on orientation, so the field-norm cost
   Σ_i (|B_i(p)| − |y_i|)² is evaluated at quasi-random (Halton) candidate positions
   covering the workspace, all at once in numpy.
2. The best well-separated candidates are refined on that cost (Levenberg–Marquardt on 3
   position unknowns).
3. For each refined position the rotation has a closed form: the weighted Wahba problem
   matching the measured field vectors and gravity (sensor frame) with the predicted ones
   (world frame), solved by SVD — so every orientation, upside-down included, is reached.
4. Each pose is polished with GTSAM's LM on the window's factors; χ², the runner-up's χ²
   and the marginal covariance decide: a unique, well-fitting, well-determined pose is a
   fix; otherwise the result says why not (unobservable, ambiguous, poor fit) and the
   caller keeps collecting data.
"""

from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.optimize import least_squares
from scipy.stats import qmc

from factors.models import field_norm
from magfg.estimators.blocks import merge_blocks
from magfg.estimators.graph_factors import block_factors
from magfg.estimators.noise import graph_noise
from magfg.estimators.quality import MAX_REDUCED_CHI2

POSE_KEY = 0
CANDIDATE_MARGIN = 0.02  # m searched beyond each workspace face
# Two configurations make the pose observable (the paper's bound), but the position search
# fits three unknowns to the field norms, so it needs at least three.
MIN_CONFIGURATIONS = 3
MAX_REFINE_EVALUATIONS = 100  # residual evaluations of one candidate's position refinement
MIN_CONFIGURATION_SPREAD = 1e-4  # m or rad: configurations closer than this count as one


@dataclass(frozen=True)
class InitializerSettings:
    candidates: int = 4096  # Halton positions in the search box
    refine: int = 6  # best separated candidates refined
    separation: float = 0.015  # m between refined candidates
    same_pose_distance: float = 2e-3  # m: solutions closer than this (and same_pose_angle) are one
    same_pose_angle: float = np.radians(2.0)  # rad
    # A runner-up within this Δχ² of the best (after scaling by the best fit's χ²/dof, so
    # unmodelled rig errors do not make every fix look ambiguous) makes the fix ambiguous.
    ambiguity_chi2: float = 25.0
    # χ²/dof above this is no fix: no longer noise and rig error (``quality.MAX_REDUCED_CHI2``)
    # but a wrong pose or a wrong model.
    max_reduced_chi2: float = MAX_REDUCED_CHI2
    max_position_sigma: float = 5e-3  # m, largest marginal position standard deviation of a fix
    max_rotation_sigma: float = np.radians(3.0)  # rad


@dataclass
class InitResult:
    """The outcome of one initialization attempt."""

    ok: bool
    reason: str  # "fix", or why there is none
    rotation: np.ndarray | None = None  # (3, 3) world from sensor
    position: np.ndarray | None = None  # (3,) m, world
    covariance: np.ndarray | None = None  # (6, 6) in [ω, v]
    reduced_chi2: float = float("nan")
    runner_up_delta_chi2: float = float("inf")  # scaled by the best fit's χ²/dof
    configurations: int = 0


def _wahba(vectors_sensor, vectors_world, weights):
    """R (world from sensor) minimizing Σ w |v_world − R v_sensor|² (SVD, proper rotation)."""
    B = np.einsum("k,ki,kj->ij", weights, vectors_world, vectors_sensor)
    U, _, Vt = np.linalg.svd(B)
    d = np.sign(np.linalg.det(U @ Vt))
    return U @ np.diag([1.0, 1.0, d]) @ Vt


class GlobalInitializer:
    """Finds a pose from blocks of samples without any prior (see module docstring)."""

    def __init__(self, rig, epm_moment, settings=None, seed=0):
        self.rig = rig
        self.epm_moment = np.asarray(epm_moment, dtype=float)
        self.settings = settings or InitializerSettings()
        self.noise = graph_noise(rig)
        self.field_model = rig.field_model
        half = rig.workspace_side / 2.0 + CANDIDATE_MARGIN
        sampler = qmc.Halton(d=3, seed=seed)
        self.candidates = qmc.scale(sampler.random(self.settings.candidates), [-half] * 3, [half] * 3)

    def solve(self, blocks):
        """Try to fix the pose from ``blocks`` (``magfg.estimators.blocks.Block``), assumed static."""
        window = merge_blocks(blocks)
        mag, epm_position, epm_axis, up = window.mag, window.epm_position, window.epm_axis, window.up_sensor
        k = len(mag)
        if k < MIN_CONFIGURATIONS:
            return InitResult(False, f"waiting: {k} usable EPM configuration(s), the position search needs "
                                     f"{MIN_CONFIGURATIONS}", configurations=k)
        spread = max(np.ptp(epm_position, axis=0).max(), np.ptp(epm_axis, axis=0).max())
        if spread < MIN_CONFIGURATION_SPREAD:
            return InitResult(False, "unobservable: the EPM configuration does not change over the window, "
                                     "so rotation about gravity cannot be resolved", configurations=k)
        if up is None:
            return InitResult(False, "unobservable: no usable accelerometer reading in the window", configurations=k)
        positions = self._refined_positions(mag, epm_position, epm_axis)
        graph = gtsam.NonlinearFactorGraph()
        for factor in block_factors(POSE_KEY, window, self.epm_moment, self.noise, self.rig.up_world,
                                    field_model=self.field_model):
            graph.add(factor)
        solutions = [self._polish(graph, self._orientation(p, mag, epm_position, epm_axis, up), p) for p in positions]
        return self._decide(graph, solutions, k)

    def _norm_costs(self, points, measured_norm, epm_position, epm_axis):
        """Σ_i (|B_i(p)| − |y_i|)² for candidate points (C, 3), chunked to bound memory."""
        chunk = max(1, 400_000 // (len(measured_norm) * len(self.epm_moment)))
        costs = []
        for start in range(0, len(points), chunk):
            p = points[start:start + chunk, None, :]
            field, _ = self.field_model(p, epm_position, epm_axis, self.epm_moment)
            residual = np.linalg.norm(field, axis=-1) - measured_norm
            costs.append(np.sum(residual**2, axis=-1))
        return np.concatenate(costs)

    def _refined_positions(self, mag, epm_position, epm_axis):
        measured_norm = np.linalg.norm(mag, axis=-1)
        order = np.argsort(self._norm_costs(self.candidates, measured_norm, epm_position, epm_axis))
        chosen = []
        for i in order:
            p = self.candidates[i]
            if all(np.linalg.norm(p - q) >= self.settings.separation for q in chosen):
                chosen.append(p)
            if len(chosen) == self.settings.refine:
                break
        identity = np.eye(3)

        def residual(p):
            return (field_norm(identity, p, epm_position, epm_axis, self.epm_moment, self.field_model)[0] - measured_norm) / self.noise.field

        def jacobian(p):
            return field_norm(identity, p, epm_position, epm_axis, self.epm_moment, self.field_model)[1][:, 0, 3:] / self.noise.field

        # From a good candidate LM converges in a few steps; the cap stops it chasing a field no
        # position explains (e.g. all zero: the optimum is at infinity) for hundreds of evaluations.
        return [least_squares(residual, p0, jac=jacobian, method="lm", max_nfev=MAX_REFINE_EVALUATIONS).x
                for p0 in chosen]

    def _orientation(self, position, mag, epm_position, epm_axis, up):
        field_world, _ = self.field_model(position, epm_position, epm_axis, self.epm_moment)
        k = len(mag)
        # Weigh gravity as k field readings of the window's mean power (at least the noise: an all-zero field).
        power = max(np.mean(np.sum(mag**2, axis=-1)), self.noise.field**2)
        gravity_weight = k * (self.noise.field / self.noise.gravity) ** 2 / power
        weights = np.concatenate([np.ones(k), [gravity_weight]])
        return _wahba(np.vstack([mag, up]), np.vstack([field_world, self.rig.up_world]), weights)

    def _polish(self, graph, rotation, position):
        values = gtsam.Values()
        values.insert(POSE_KEY, gtsam.Pose3(gtsam.Rot3(rotation), position))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(50)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        return result, 2.0 * graph.error(result)

    def _decide(self, graph, solutions, k):
        solutions.sort(key=lambda s: s[1])
        best, best_chi2 = solutions[0]
        pose = best.atPose3(POSE_KEY)
        dof = max(1, sum(graph.at(i).dim() for i in range(graph.size())) - 6)
        reduced = best_chi2 / dof
        runner_up = float("inf")
        for other, chi2 in solutions[1:]:
            q = other.atPose3(POSE_KEY)
            different = (np.linalg.norm(q.translation() - pose.translation()) > self.settings.same_pose_distance
                         or np.linalg.norm(gtsam.Rot3.Logmap(pose.rotation().between(q.rotation())))
                         > self.settings.same_pose_angle)
            if different:
                runner_up = (chi2 - best_chi2) / max(1.0, best_chi2 / dof)
                break
        result = InitResult(False, "", pose.rotation().matrix(), np.asarray(pose.translation()),
                            reduced_chi2=reduced, runner_up_delta_chi2=runner_up, configurations=k)
        try:
            result.covariance = gtsam.Marginals(graph, best).marginalCovariance(POSE_KEY)
        except RuntimeError:
            result.reason = "unobservable: the window's information matrix is singular"
            return result
        position_sigma = np.sqrt(np.linalg.eigvalsh(result.covariance[3:, 3:]).max())
        rotation_sigma = np.sqrt(np.linalg.eigvalsh(result.covariance[:3, :3]).max())
        s = self.settings
        if reduced > s.max_reduced_chi2:
            result.reason = f"poor fit: χ²/dof = {reduced:.1f} > {s.max_reduced_chi2:g}"
        elif runner_up < s.ambiguity_chi2:
            result.reason = f"ambiguous: a distinct pose fits within Δχ² = {runner_up:.1f}"
        elif position_sigma > s.max_position_sigma or rotation_sigma > s.max_rotation_sigma:
            result.reason = (f"poorly determined: σ_position = {1e3 * position_sigma:.1f} mm, "
                             f"σ_rotation = {np.degrees(rotation_sigma):.1f}°")
        else:
            result.ok, result.reason = True, "fix"
        return result
