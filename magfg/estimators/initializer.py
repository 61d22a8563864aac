"""Global pose initialization with no prior: find T from a window of EPM configurations.

1. Position search. |B| does not depend on orientation, so the field-norm cost
   Σ_i (|B_i(p)| − |y_i|)² over a few configurations spread over the window is evaluated at
   quasi-random (Halton) candidate positions covering the workspace, vectorized in numpy.
2. The best well-separated candidates are refined on that cost (Levenberg–Marquardt on 3
   position unknowns).
3. For each refined position the rotation has a closed form: the weighted Wahba problem
   matching the measured field vectors and gravity (sensor frame) with the predicted ones
   (world frame), solved by SVD — so every orientation, upside-down included, is reached.
4. Each pose is polished with GTSAM's LM on the window's factors; χ², the runner-up's χ²
   and the marginal covariance decide: a unique, well-fitting, well-determined pose is a
   fix; otherwise the result says why not (unobservable, ambiguous, poor fit) and the
   caller keeps collecting data.

A window is assumed static unless the caller says the sensor moves (``moving=True``, e.g. from
``magfg.estimators.motion.RestDetector``). Then the pose is the one at the window's last sample
with a velocity key beside it, and every configuration is at its own pose predicted from the
IMU readings (``magfg.estimators.motion.in_block_offsets``: the gyro's rotation, the
accelerometer's specific force; without a gyro, constant velocity): steps 1–3 run on the field
and accelerometer readings rotated into the key's frame, the polish on ``moving_block_factor``
with a velocity prior of the robot's top speed and, with a gyro, a gyro-bias key under the turn-on
bias' prior (the offsets follow it to first order: ``motion.gyro_bias_sensitivity``; without it, a
0.3 °/s bias left fixes several degrees off), and the accelerometer's direction stands for gravity
only to within the robot's largest acceleration (rig.toml [robot]). Keep a moving window short (the
smoother's ``moving_init_window``): over it the accelerometer's uncorrected bias and, for the
position search, the travel must stay small against the field's resolution.

The search is anytime (``Search``): its work is cut into pieces, each charged in work units
before it runs (one unit ≈ one EPM field evaluation at one point in the vectorized candidate
scoring; the other pieces are charged with the ``PIECE_UNITS`` weights below, calibrated in
``benchmarks/bench_reinit.py``), so a real-time caller spends at most a budget per block and
resumes the same attempt at the next block. An attempt with a seed pose (the last good one)
polishes the seed first and falls back to the global search only if that gives no fix.
``solve`` is one attempt on an unbounded budget.
"""

import math
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.optimize import least_squares
from scipy.stats import chi2 as chi2_distribution, qmc

from dataclasses import replace

from factors.gtsam_factors import gravity_factor, noise_model
from magfg.estimators.blocks import merge_blocks, unit_direction
from magfg.estimators.graph_factors import block_factors
from magfg.estimators.imu import bias_prior_sigmas
from magfg.estimators.motion import gyro_bias_sensitivity, in_block_offsets, moving_block_factor
from magfg.estimators.noise import graph_noise
from magfg.estimators.quality import MAX_REDUCED_CHI2

POSE_KEY = 0
VELOCITY_KEY = 1  # a moving window's velocity (m/s, world)
GYRO_BIAS_KEY = 2  # a moving window's gyro bias beyond the caller's estimate (rad/s, sensor frame)
CANDIDATE_MARGIN = 0.02  # m searched beyond each workspace face
# Two configurations make the pose observable (the paper's bound), but the position search
# fits three unknowns to the field norms, so it needs at least three.
MIN_CONFIGURATIONS = 3
MAX_REFINE_EVALUATIONS = 100  # residual evaluations of one candidate's position refinement
MIN_CONFIGURATION_SPREAD = 1e-4  # m or rad: configurations closer than this count as one
MAX_POLISH_ITERATIONS = 50  # GTSAM LM iterations of one pose's polish
SCORE_CHUNK = 256  # candidate positions scored per piece
SCORE_CONFIGURATIONS = 8  # configurations, evenly spread over the window, that rank the candidates
REFINE_EVALUATIONS_PER_PIECE = 10  # residual evaluations of one refinement piece
# Work units of one piece of each kind: (fixed, per field evaluation at one point, i.e. per
# configuration × EPM); one unit ≈ InitializerSettings.unit_seconds (benchmarks/bench_reinit.py).
PIECE_UNITS = {
    "check": (1000.0, 4.0),  # the window's checks and factors; a Wahba rotation
    "score": (0.0, 1.0),  # per candidate scored
    "refine": (225.0, 0.5),  # per residual evaluation (with its Jacobian) of the position refinement
    "polish": (1200.0, 0.5),  # per GTSAM LM iteration
    "decide": (1600.0, 1.0),  # the marginal covariance and the verdict
}


def fix_chi2_limit(settings, dof):
    """The largest χ²/dof of a fix on ``dof`` degrees of freedom (``InitializerSettings``)."""
    if settings.fix_chi2_quantile is None:
        return settings.max_reduced_chi2
    return min(settings.max_reduced_chi2, chi2_distribution.ppf(settings.fix_chi2_quantile, dof) / dof)


def piece_units(kind, size, count=1):
    """Work units of ``count`` pieces' worth of ``kind`` on ``size`` field evaluations per point."""
    fixed, per_evaluation = PIECE_UNITS[kind]
    return count * (fixed + per_evaluation * size)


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
    # A fix is a claim made with no prior to contradict it, so its window must also pass the χ² test
    # of the noise model: χ² at most this quantile of the χ² distribution of its degrees of freedom
    # (1.4-1.5 × dof at the windows' 80-160 dof). Measured (m = 1-3, static to 30 mm/s, 170 runs):
    # fixes on the nominal rig have χ²/dof below 0.9 (the budget's ε is conservative), on a calibrated
    # or oracle rig 0.7-1.3; a sign-flipped field, which no pose explains, found windows at 2.5 and 3.3.
    # None: max_reduced_chi2 alone.
    fix_chi2_quantile: float | None = 0.999
    max_position_sigma: float = 5e-3  # m, largest marginal position standard deviation of a fix
    max_rotation_sigma: float = np.radians(3.0)  # rad
    # Real time: a real-time caller spends on the search at most this fraction of each block's
    # duration, at unit_seconds of compute per work unit (one core, benchmarks/bench_reinit.py).
    budget_fraction: float = 0.8
    # s of compute per work unit, an upper bound (benchmarks/bench_reinit.py: 0.5-0.75 µs on average and
    # at most 0.9 µs for any kind of piece on a quiet 2-core machine), so a search block costs at most
    # about 0.3 of the block's duration, 0.6 on a machine twice as slow. (At 3 µs a fresh search took
    # 2-3 blocks and the first fix came after 1 s of data on a tenth of the poses.)
    unit_seconds: float = 1.5e-6


@dataclass
class InitResult:
    """The outcome of one initialization attempt."""

    ok: bool
    reason: str  # "fix", or why there is none
    rotation: np.ndarray | None = None  # (3, 3) world from sensor
    position: np.ndarray | None = None  # (3,) m, world
    covariance: np.ndarray | None = None  # (6, 6) in [ω, v]
    velocity: np.ndarray | None = None  # (3,) m/s world, of a moving window (the pose is at its last sample)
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
        if not (0 < self.settings.budget_fraction <= 1 and self.settings.unit_seconds > 0):
            raise ValueError(f"the search budget needs 0 < budget_fraction ≤ 1 and unit_seconds > 0, got "
                             f"{self.settings.budget_fraction} and {self.settings.unit_seconds}")
        quantile = self.settings.fix_chi2_quantile
        if quantile is not None and not 0 < quantile < 1:
            raise ValueError(f"fix_chi2_quantile must be in (0, 1) or None, got {quantile}")
        self.noise = graph_noise(rig)
        self.field_model = rig.field_model
        half = rig.workspace_side / 2.0 + CANDIDATE_MARGIN
        sampler = qmc.Halton(d=3, seed=seed)
        self.candidates = qmc.scale(sampler.random(self.settings.candidates), [-half] * 3, [half] * 3)

    def block_budget(self, seconds):
        """Work units a real-time caller may spend per block of ``seconds`` of data."""
        return int(self.settings.budget_fraction * seconds / self.settings.unit_seconds)

    def solve(self, blocks):
        """Try to fix the pose from ``blocks`` (``magfg.estimators.blocks.Block``), assumed static."""
        return self.search(blocks).advance(math.inf)

    def search(self, blocks, seed=None, moving=False, bias=None):
        """A resumable attempt (``Search``) on ``blocks``; ``seed`` (gtsam.Pose3, world from sensor)
        is tried first. ``moving``: the sensor moves over the window (module docstring), its IMU
        readings corrected by ``bias`` (a ``gtsam.imuBias.ConstantBias``, default zero)."""
        return Search(self, blocks, seed, moving, bias)

    def _window_reason(self, window):
        """Why the window cannot give a fix, or None."""
        k = len(window.mag)
        if k < MIN_CONFIGURATIONS:
            return f"waiting: {k} usable EPM configuration(s), the position search needs {MIN_CONFIGURATIONS}"
        spread = max(np.ptp(window.epm_position, axis=0).max(), np.ptp(window.epm_axis, axis=0).max())
        if spread < MIN_CONFIGURATION_SPREAD:
            return "unobservable: the EPM configuration does not change over the window, so rotation about " \
                   "gravity cannot be resolved"
        if window.up_sensor is None:
            return "unobservable: no usable accelerometer reading in the window"
        return None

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

    def _separated(self, costs):
        """The best ``refine`` candidates at least ``separation`` apart."""
        chosen = []
        for i in np.argsort(costs):
            p = self.candidates[i]
            if all(np.linalg.norm(p - q) >= self.settings.separation for q in chosen):
                chosen.append(p)
            if len(chosen) == self.settings.refine:
                break
        return chosen

    def _norm_residual(self, window, measured_norm):
        """(residual, jacobian) of the field norms in σ, functions of the position (m, world) alone;
        one field evaluation serves both at a position (LM asks for them at the same points)."""
        last = {}

        def evaluate(p):
            if last.get("position") != tuple(p):
                field, gradient = self.field_model(p, window.epm_position, window.epm_axis, self.epm_moment)
                norm = np.linalg.norm(field, axis=-1)
                last.update(position=tuple(p), norm=norm, slope=np.einsum("ki,kij->kj", field, gradient) / norm[:, None])
            return last

        return (lambda p: (evaluate(p)["norm"] - measured_norm) / self.noise.field,
                lambda p: evaluate(p)["slope"] / self.noise.field)

    def _orientation(self, position, mag, epm_position, epm_axis, up):
        field_world, _ = self.field_model(position, epm_position, epm_axis, self.epm_moment)
        k = len(mag)
        # Weigh gravity as k field readings of the window's mean power (at least the noise: an all-zero field).
        power = max(np.mean(np.sum(mag**2, axis=-1)), self.noise.field**2)
        gravity_weight = k * (self.noise.field / self.noise.gravity) ** 2 / power
        weights = np.concatenate([np.ones(k), [gravity_weight]])
        return _wahba(np.vstack([mag, up]), np.vstack([field_world, self.rig.up_world]), weights)

    def _decide(self, graph, solutions, k, moving=False):
        solutions.sort(key=lambda s: s[1])
        best, best_chi2 = solutions[0]
        pose = best.atPose3(POSE_KEY)
        # (a moving window's velocity prior adds as many rows as the velocity unknowns)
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
                            velocity=np.asarray(best.atVector(VELOCITY_KEY)) if moving else None,
                            reduced_chi2=reduced, runner_up_delta_chi2=runner_up, configurations=k)
        try:
            result.covariance = gtsam.Marginals(graph, best).marginalCovariance(POSE_KEY)
        except RuntimeError:
            result.reason = "unobservable: the window's information matrix is singular"
            return result
        position_sigma = np.sqrt(np.linalg.eigvalsh(result.covariance[3:, 3:]).max())
        rotation_sigma = np.sqrt(np.linalg.eigvalsh(result.covariance[:3, :3]).max())
        s = self.settings
        limit = fix_chi2_limit(s, dof)
        if reduced > limit:
            result.reason = f"poor fit: χ²/dof = {reduced:.2f} > {limit:.2f} at {dof} dof"
        elif runner_up < s.ambiguity_chi2:
            result.reason = f"ambiguous: a distinct pose fits within Δχ² = {runner_up:.1f}"
        elif position_sigma > s.max_position_sigma or rotation_sigma > s.max_rotation_sigma:
            result.reason = (f"poorly determined: σ_position = {1e3 * position_sigma:.1f} mm, "
                             f"σ_rotation = {np.degrees(rotation_sigma):.1f}°")
        else:
            result.ok, result.reason = True, "fix"
        return result


class Search:
    """One anytime initialization attempt on a fixed window of blocks.

    ``advance(budget)`` runs pieces of the attempt while their work units fit ``budget`` and
    returns the ``InitResult`` once the attempt is decided, else None (call again later: the
    attempt resumes where it stopped). A piece larger than a whole budget still runs when it is
    the first of its call (the search never stalls) and is counted in ``overruns``.
    ``units`` is the total spent so far, ``last_piece`` the kind of the last piece run
    ("check", "score", "refine", "polish", "decide").
    """

    def __init__(self, initializer, blocks, seed=None, moving=False, bias=None):
        self.initializer = initializer
        self.window = merge_blocks(blocks)
        self.moving = bool(moving)
        # What steps 1-3 see: the readings in the frame of the key (the window's last sample).
        self.view = self.window
        self.gyro_bias = None  # a moving window's ``gyro_bias_sensitivity``, with a gyro
        if self.moving:
            window = self.window
            with_gyro = window.imu_ok and window.gyro is not None
            self.offsets = in_block_offsets(window, initializer.rig.gravity_world, bias, with_imu=with_gyro)
            self.gyro_bias = gyro_bias_sensitivity(window, bias) if with_gyro else None
            D = self.offsets[1]
            up = window.up_sensor
            if with_gyro and len(D):
                up = unit_direction(np.einsum("kij,kj->i", D, window.accel[window.field_index]))
            self.view = replace(window, mag=np.einsum("kij,kj->ki", D, window.mag), up_sensor=up)
        self.units = 0.0
        self.overruns = 0
        self.result = None
        self.last_piece = None
        self._steps = self._attempt(seed)
        self._next = next(self._steps)

    @property
    def next_cost(self):
        """Work units of the next piece ``advance`` would run (0 once decided)."""
        return 0.0 if self.result is not None else self._next[1]

    def advance(self, budget):
        spent = 0.0
        while self.result is None:
            kind, cost = self._next
            if spent + cost > budget:
                if spent > 0:
                    return None
                self.overruns += 1
            spent += cost
            self.units += cost
            self.last_piece = kind
            try:
                self._next = self._steps.send(None)
            except StopIteration as done:
                self.result = done.value
        return self.result

    def _graph(self, with_gyro_bias=True):
        """The window's factors on the pose key (and, moving, the velocity key and with a gyro, unless
        not ``with_gyro_bias``, the gyro bias key, each with its prior)."""
        ini, window = self.initializer, self.window
        graph = gtsam.NonlinearFactorGraph()
        if not self.moving:
            for factor in block_factors(POSE_KEY, window, ini.epm_moment, ini.noise, ini.rig.up_world,
                                        field_model=ini.field_model):
                graph.add(factor)
            return graph
        sigmas = noise_model(ini.noise.field_sigmas(window.mag).ravel())
        gyro_bias = None if self.gyro_bias is None or not with_gyro_bias else (GYRO_BIAS_KEY, *self.gyro_bias)
        graph.add(moving_block_factor(POSE_KEY, VELOCITY_KEY, window, self.offsets, ini.epm_moment, sigmas,
                                      ini.field_model, bias_sensitivity=gyro_bias))
        if gyro_bias is not None:  # the turn-on bias, which the caller's estimate may not have removed
            graph.add(gtsam.PriorFactorVector(GYRO_BIAS_KEY, np.zeros(3), gtsam.noiseModel.Diagonal.Sigmas(
                bias_prior_sigmas(ini.rig, 0.0)[3:])))
        if self.view.up_sensor is not None:
            sigma = np.hypot(ini.noise.gravity / np.sqrt(window.accel_count),
                             ini.rig.robot.max_acceleration / ini.noise.gravity_norm)
            graph.add(gravity_factor(POSE_KEY, self.view.up_sensor, ini.rig.up_world, noise_model([sigma] * 3)))
        graph.add(gtsam.PriorFactorVector(VELOCITY_KEY, np.zeros(3),
                                          gtsam.noiseModel.Isotropic.Sigma(3, ini.rig.robot.max_speed)))
        return graph

    def _values(self, pose):
        values = gtsam.Values()
        values.insert(POSE_KEY, pose)
        if self.moving:
            values.insert(VELOCITY_KEY, np.zeros(3))
        return values

    def _polish_from(self, graphs, pose, size):
        """Generator: the polish of ``pose`` on ``graphs`` = (the graph, the graph without the gyro-bias
        key); returns (values, χ²). With a gyro-bias key the pose is polished without it first: a
        free bias from a start far off wanders into wrong basins (the rows are first order in it)."""
        graph, without_bias = graphs
        values = self._values(pose)
        if self.gyro_bias is not None:
            values, _ = yield from self._polish(without_bias, values, size)
            values.insert(GYRO_BIAS_KEY, np.zeros(3))
        return (yield from self._polish(graph, values, size))

    def _attempt(self, seed):
        """Generator: yields each piece's (kind, cost in work units) before running it; returns the InitResult."""
        ini, window = self.initializer, self.view
        k = len(window.mag)
        size = k * len(ini.epm_moment)  # field evaluations at one point
        yield "check", piece_units("check", size)
        reason = ini._window_reason(window)
        if reason is not None:
            return InitResult(False, reason, configurations=k)
        graphs = (self._graph(), self._graph(with_gyro_bias=False)) if self.gyro_bias is not None else (self._graph(),) * 2
        graph = graphs[0]
        if seed is not None:
            seeded = yield from self._polish_from(graphs, seed, size)
            yield "decide", piece_units("decide", size)
            result = ini._decide(graph, [seeded], k, self.moving)
            if result.ok:
                return result
        measured_norm = np.linalg.norm(window.mag, axis=-1)
        # The ranking needs only a coarse cost; the refinement and the polish use every configuration.
        pick = np.unique(np.linspace(0, k - 1, min(k, SCORE_CONFIGURATIONS)).round().astype(int))
        costs = []
        for start in range(0, len(ini.candidates), SCORE_CHUNK):
            points = ini.candidates[start:start + SCORE_CHUNK]
            yield "score", piece_units("score", len(pick) * len(ini.epm_moment), len(points))
            costs.append(ini._norm_costs(points, measured_norm[pick], window.epm_position[pick], window.epm_axis[pick]))
        residual, jacobian = ini._norm_residual(window, measured_norm)
        solutions = []
        for p in ini._separated(np.concatenate(costs)):
            p = yield from self._refine(residual, jacobian, p, size)
            yield "check", piece_units("check", size)
            rotation = ini._orientation(p, window.mag, window.epm_position, window.epm_axis, window.up_sensor)
            solutions.append((yield from self._polish_from(graphs, gtsam.Pose3(gtsam.Rot3(rotation), p), size)))
        yield "decide", piece_units("decide", size)
        return ini._decide(graph, solutions, k, self.moving)

    @staticmethod
    def _refine(residual, jacobian, p, size):
        """Generator: LM on the field-norm cost from ``p`` in pieces of a few evaluations, at most
        ``MAX_REFINE_EVALUATIONS`` in all (from a good candidate it converges in a few; the cap
        stops it chasing a field no position explains, e.g. all zero: the optimum is at infinity)."""
        evaluations = 0
        while evaluations < MAX_REFINE_EVALUATIONS:
            step = min(REFINE_EVALUATIONS_PER_PIECE, MAX_REFINE_EVALUATIONS - evaluations)
            yield "refine", piece_units("refine", size, step)
            fit = least_squares(residual, p, jac=jacobian, method="lm", max_nfev=step)
            p, evaluations = fit.x, evaluations + step
            if fit.status != 0:  # converged (0: evaluation cap reached)
                break
        return p

    @staticmethod
    def _polish(graph, values, size):
        """Generator: GTSAM's LM on the window from ``values``, one iteration per piece; returns
        (values, χ²)."""
        params = gtsam.LevenbergMarquardtParams()
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        error = optimizer.error()
        for _ in range(MAX_POLISH_ITERATIONS):
            yield "polish", piece_units("polish", size)
            optimizer.iterate()
            new_error = optimizer.error()
            converged = gtsam.checkConvergence(params, error, new_error)
            error = new_error
            if converged:
                break
        return optimizer.values(), 2.0 * error
