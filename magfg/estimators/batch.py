"""Offline refinement: every block of a recording in one Levenberg–Marquardt solve.

``static=True`` puts every block's factors on one pose: the exact maximum-likelihood pose
of a sensor that did not move. Otherwise one pose per block, joined by random-walk between
factors, found in five steps:

1. Fix: ``GlobalInitializer`` on the first block, then on a growing window (at most
   ``init_window`` s of the latest blocks) until it succeeds (no prior).
2. Track: consecutive windows of ``track_window`` s, each solved as one pose from its
   neighbour's, forward and backward from the fix — a start that follows a moving sensor.
3. Blocks alone: each block's own pose from its window's, all blocks at once (numpy);
   blocks smaller than the rig's block are grouped into segments of about that size.
4. Motion density from the data (``motion_density``): how far the single-block poses spread
   and how that spread grows with the time between them.
5. The chain: LM over all blocks with that density, from the single-block poses (where they
   are determined; else the tracked ones). Blocks that the chain does not fit are then left out
   of the chain and it is solved again, so that they do not pull their neighbours.

Every estimate is then checked by ``magfg.estimators.quality.assess``: a chain pose on its
own factors' χ² and its marginal information (``no_data`` if the block has no usable
sample); the static pose on the whole solve.
"""

from dataclasses import dataclass

import gtsam
import numpy as np

from factors.lie import se3_retract, so3_log
from magfg.estimators.calibrated import corrected_recording
from magfg.core.estimate import OUTLIER_REJECTED, Estimate
from magfg.core.sample import SampleAccount
from magfg.estimators.blocks import blocks_of, merge_blocks
from magfg.estimators.epm_steps import JUDGE_POSITION_SIGMA, JUDGE_ROTATION_SIGMA, distrusted_sides, find_epm_steps
from magfg.estimators.initializer import GlobalInitializer
from magfg.estimators.motion import REST_PROCESS_NOISE_SCALE, RestDetector, block_at_rest
from magfg.estimators.noise import graph_noise, rig_error_covariance, rig_error_terms
from magfg.estimators.quality import MAX_REDUCED_CHI2, ContinuityGate, QualityGate, assess_estimate, inflated
from magfg.estimators.solve import StackedBlocks, levenberg_marquardt, pose_arrays

# The single-block poses' errors from unmodelled rig errors follow the EPM configuration,
# which changes over about a second; the variogram is fitted beyond that, up to this span.
VARIOGRAM_LAGS = (2.0, 20.0)  # s
MISFIT_REDUCED_CHI2 = MAX_REDUCED_CHI2  # a block the chain fits worse than this is left out of it
MISFIT_ROUNDS = 8  # solves that each leave out the worst misfits: those within this factor of the worst χ²/dof
MISFIT_ROUND_SPREAD = 10.0
STEP_JUDGE_GATE = QualityGate(max_position_sigma=JUDGE_POSITION_SIGMA, max_rotation_sigma=JUDGE_ROTATION_SIGMA)
_HALF_NORMAL_MEDIAN = 0.4549  # median of χ²(1): median(d²) = 0.4549 σ² for Gaussian d
_MIN_PAIRS = 10  # pairs of usable poses a lag needs to enter the variogram


@dataclass
class BatchResult:
    estimates: list  # Estimate per block, smoothed over the whole recording, each with its quality
    account: SampleAccount
    init: object  # the InitResult of the fix
    init_blocks: int  # blocks the fix needed
    iterations: int  # LM iterations of the final solve
    final_error: float  # 0.5 Σ whitened residual²
    motion_sigmas: np.ndarray | None = None  # chain: random-walk σ [rad, m] per √s (None if static)


@dataclass(frozen=True)
class MotionDensity:
    """Random-walk densities of the chain: rotation (rad/√s) and position (m/√s), isotropic."""

    rotation: float
    position: float

    def noise(self, dt):
        """Between-factor noise over dt seconds, [ω, v] order."""
        return gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(max(dt, 1e-6)) * np.repeat([self.rotation, self.position], 3))


def _local_lm(stack, rotation, position, blocks, owner, iterations=20, tolerance=1e-10):
    """Poses (P, 3, 3), (P, 3) each fitted to its own blocks (indices ``blocks`` with pose
    ``owner``), all at once: LM with Marquardt damping per pose. Returns the poses, their χ²
    (P,) and information (P, 6, 6)."""
    count = len(rotation)

    def evaluate(R, p):
        chi2, H, g = stack.normal_equations(R[owner], p[owner], blocks)
        sums = [np.zeros((count,) + x.shape[1:]) for x in (chi2, H, g)]
        for total, x in zip(sums, (chi2, H, g)):
            np.add.at(total, owner, x)
        return sums

    chi2, H, g = evaluate(rotation, position)
    lam = np.full(count, 1e-4)
    for _ in range(iterations):
        diagonal = np.einsum("pii->pi", H)
        damped = H + (lam[:, None] * diagonal + 1e-12 * diagonal.max(axis=1, keepdims=True) + 1e-300)[..., None] * np.eye(6)
        step = -np.linalg.solve(damped, g[..., None])[..., 0]
        R2, p2 = se3_retract(rotation, position, step)
        chi2_2, H2, g2 = evaluate(R2, p2)
        better = chi2_2 <= chi2
        decrease = np.where(better, chi2 - chi2_2, 0.0)
        rotation, position = np.where(better[:, None, None], R2, rotation), np.where(better[:, None], p2, position)
        chi2, H, g = np.where(better, chi2_2, chi2), np.where(better[:, None, None], H2, H), np.where(better[:, None], g2, g)
        lam = np.where(better, lam / 10.0, lam * 10.0)
        if np.all(better & (decrease <= tolerance * np.maximum(chi2, 1.0))):
            break
    return rotation, position, chi2, H


def determined(information, gate):
    """Which poses (P,) their information (P, 6, 6) determines within the gate's σ limits:
    ``magfg.estimators.quality.worst_sigmas`` for many poses at once. In the gate's scaled
    tangent the covariance's rotation and position blocks must have no eigenvalue above 1."""
    scale = np.repeat([gate.max_rotation_sigma, gate.max_position_sigma], 3)
    scaled = scale[:, None] * np.asarray(information, dtype=float) * scale[None, :]
    result = np.all(np.isfinite(scaled), axis=(1, 2))
    # Below 1e-9 (σ beyond 3·10⁴ × the limit, or an exactly singular information) nothing is determined.
    result[result] = np.linalg.eigvalsh(scaled[result])[:, 0] > 1e-9
    covariance = np.linalg.inv(scaled[result])
    result[result] = ((np.linalg.eigvalsh(covariance[:, :3, :3])[:, -1] <= 1.0)
                      & (np.linalg.eigvalsh(covariance[:, 3:, 3:])[:, -1] <= 1.0))
    return result


def _track(stack, count, fix_blocks, fix_rotation, fix_position, window, gate):
    """Start poses (B, 3, 3), (B, 3): the fix on its blocks, then windows of ``window`` blocks
    solved one after another outward from it, each from its neighbour's pose (kept, if the
    window does not determine a pose)."""
    rotation, position = np.empty((count, 3, 3)), np.empty((count, 3))
    first, last = fix_blocks
    rotation[first:last], position[first:last] = fix_rotation, fix_position
    spans = [(a, min(a + window, count), a - 1) for a in range(last, count, window)]
    spans += [(max(0, b - window), b, b) for b in range(first, 0, -window)]
    for lo, hi, neighbour in spans:
        blocks = np.arange(lo, hi)
        R, p, _, H = _local_lm(stack, rotation[neighbour][None], position[neighbour][None], blocks,
                               np.zeros(len(blocks), dtype=int), iterations=3)
        if not determined(H, gate)[0]:
            R, p = rotation[neighbour][None], position[neighbour][None]
        rotation[lo:hi], position[lo:hi] = R[0], p[0]
    return rotation, position


def _variogram_fit(increments, usable, dt, lags):
    """(intercept, slope) of the robust variance of lag-k increments (per axis, between usable
    poses) against k·dt; None with fewer than two lags of enough pairs."""
    pairs = [usable[:-k] & usable[k:] for k in lags]
    fitted = [(k, np.median(increments(k)[both] ** 2)) for k, both in zip(lags, pairs) if both.sum() >= _MIN_PAIRS]
    if len(fitted) < 2:
        return None
    k, median = np.array(fitted).T
    slope, intercept = np.polyfit(k * dt, median / _HALF_NORMAL_MEDIAN, 1)
    return max(intercept, 0.0), slope


def motion_density(rotation, position, information, t, usable=None, fallback=None):
    """Random-walk densities that fit the single-block poses (B, 3, 3), (B, 3) with their own
    information (B, 6, 6) at block times t (B,), of which ``usable`` (B,) (default: all with
    a positive definite information) are well determined. Where the data are too few to
    tell, ``fallback`` (a ``MotionDensity``) is used.

    For a random walk q seen through estimates of scatter σ², the variance of lag-τ
    differences is 2σ² + q·τ (a variogram); a steady drift adds to the slope. Fitted beyond
    the correlation time of the rig errors (``VARIOGRAM_LAGS``), the intercept gives the
    estimates' actual scatter σ², which unmodelled rig errors make far larger than the
    information claims, and the slope gives q; a slope the data cannot tell from zero is
    held at the scatter over the whole recording (σ² per duration). The chain then uses
    q × claimed / actual scatter, so that the block factors (whose information is kept as
    the noise model states it) and the motion weigh each other as the data show.
    """
    count = len(t)
    dt = float(np.median(np.diff(t))) if count > 1 else 1.0
    duration = max(t[-1] - t[0], dt)
    lo, hi = (int(round(x / dt)) for x in VARIOGRAM_LAGS)
    lags = np.arange(max(lo, 1), min(hi, (count - 1) // 3) + 1)  # each lag with ≥ 2/3 of the poses paired
    definite = np.all(np.isfinite(information), axis=(1, 2))
    definite[definite] = np.linalg.eigvalsh(information[definite])[:, 0] > 0
    usable = definite if usable is None else definite & usable
    claimed = np.full((count, 6), np.inf)
    claimed[usable] = np.einsum("bii->bi", np.linalg.inv(information[usable]))
    densities = []
    increments = {
        "rotation": lambda k: so3_log(np.einsum("bji,bjk->bik", rotation[:-k], rotation[k:])),
        "position": lambda k: position[k:] - position[:-k],
    }
    for axes, name in ((slice(0, 3), "rotation"), (slice(3, 6), "position")):
        claimed_variance = float(np.median(claimed[usable, axes])) if usable.any() else np.inf
        fit = _variogram_fit(increments[name], usable, dt, lags) if np.isfinite(claimed_variance) else None
        if fit is None:
            densities.append(getattr(fallback, name))
            continue
        intercept, slope = fit
        scatter = max(intercept / 2.0, claimed_variance)
        q = max(slope, scatter / duration)
        densities.append(np.sqrt(q * claimed_variance / scatter))
    return MotionDensity(*densities)


def _chain(stack, keys, blocks, rotation, position, density, at_rest, rest_density):
    """LM over the pose chain from per-block poses; returns the SolveResult. Two consecutive blocks
    that the IMU saw at rest (``at_rest`` (B,)) are joined with ``rest_density``, as in the smoother."""
    between = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for i, key in enumerate(keys):
        values.insert(key, gtsam.Pose3(gtsam.Rot3(rotation[i]), position[i]))
        if i:
            joint = rest_density if at_rest[i - 1] and at_rest[i] else density
            between.add(gtsam.BetweenFactorPose3(keys[i - 1], key, gtsam.Pose3(), joint.noise(blocks[i].t - blocks[i - 1].t)))
    stack.extra = between
    return levenberg_marquardt(stack, values)


def _without_misfits(stack, solved, keys, trusted):
    """Leave out of the chain the blocks whose data the chain's poses do not explain (wrong EPM
    poses, a motion the motion model does not allow), so that they do not pull their neighbours,
    and solve again; their poses are then the motion model's. (With the rig errors in the noise
    model, a block the chain misfits is wrong data or wrong motion even when some pose of its own
    fits it: a frozen arm report near the EPMs' true states can.) The worst misfits go first, round
    by round: wrong blocks that pull a stiff chain (a sensor at rest) make their neighbours misfit too.
    Blocks not ``trusted`` (B,) stay out."""
    dof = np.maximum(stack.rows - 6, 1)
    for _ in range(MISFIT_ROUNDS):
        rotation, position = pose_arrays(solved.values, keys)
        chi2, _, _ = stack.normal_equations(rotation, position)
        reduced = chi2 / dof
        misfit = stack.active & (reduced > MISFIT_REDUCED_CHI2)
        if not misfit.any():
            break
        worst = misfit & (reduced >= reduced[misfit].max() / MISFIT_ROUND_SPREAD)
        if not np.any(stack.active & ~worst):
            break  # the chain explains no block: left as it is (its estimates are judged on their own fit)
        stack.active[worst] = False
        solved = levenberg_marquardt(stack, solved.values)
    # blocks left out while the chain was still pulled, that fit it now, come back
    chi2, _, _ = stack.normal_equations(*pose_arrays(solved.values, keys))
    fitting = ~stack.active & trusted & (chi2 / dof <= MISFIT_REDUCED_CHI2)
    if fitting.any():
        stack.active[fitting] = True
        solved = levenberg_marquardt(stack, solved.values)
    return solved


def batch_refine(recording, rig, block=None, static=False, init_window=4.0, track_window=4.0, covariances=True,
                 initializer=None, gate=QualityGate()):
    """Smoothed pose, covariance and quality for every block of ``recording``.

    With ``rig.calibration`` the recording is corrected first (``corrected_recording``; an
    ``initializer`` given must then use the true moments). Raises ValueError naming the reason
    when no fix can be found in the whole recording, or for a calibration of another EPM count.
    """
    if rig.calibration is not None:
        recording = corrected_recording(recording, rig.calibration)
    block = rig.block if block is None else int(block)
    if block < 1:
        raise ValueError(f"block must be at least 1 sample, got {block}")
    account = SampleAccount()
    steps = find_epm_steps(recording.t, recording.epm_position, recording.epm_axis, rig)
    blocks = blocks_of(recording, block, account, rig=rig, epm_steps=steps)
    if not blocks:
        raise ValueError(f"the recording has {recording.n_samples} samples, fewer than one block of {block}")
    initializer = initializer or GlobalInitializer(rig, recording.epm_moment)
    window = max(1, int(round(init_window * rig.rate / block)))  # blocks, as the smoother's search
    for count in range(1, len(blocks) + 1):
        init = initializer.solve(blocks[max(0, count - window):count])
        if init.ok:
            break
    if not init.ok:
        raise ValueError(f"no pose fix anywhere in the recording: {init.reason}")
    keys = [gtsam.symbol("x", 0 if static else i) for i in range(len(blocks))]
    detector = RestDetector(rig.imu)
    at_rest = np.array([bool(block_at_rest(detector, b)) for b in blocks])  # by the IMU's rest test
    noise = graph_noise(rig)
    stack = StackedBlocks(blocks, keys, recording.epm_moment, noise, rig.up_world, field_model=rig.field_model)
    density, distrusted = None, np.full(len(blocks), None, dtype=object)
    if static:
        values = gtsam.Values()
        values.insert(keys[0], gtsam.Pose3(gtsam.Rot3(init.rotation), init.position))
        solved = levenberg_marquardt(stack, values)
    else:
        track = max(1, int(round(track_window * rig.rate / block)))
        rotation, position = _track(stack, len(blocks), (max(0, count - window), count), init.rotation,
                                    init.position, track, gate)
        # Segments of about the rig's block of configurations (one block by default) alone:
        # those that determine their pose start the chain there and give its motion density.
        owner = np.arange(len(blocks)) // max(1, int(np.ceil(rig.block / block)))
        first = np.flatnonzero(np.diff(owner, prepend=-1))
        R, p, chi2, H = _local_lm(stack, rotation[first], position[first], np.arange(len(blocks)), owner, iterations=4)
        alone = determined(H, gate)
        rotation[alone[owner]], position[alone[owner]] = R[owner][alone[owner]], p[owner][alone[owner]]
        ends = np.append(first[1:] - 1, len(blocks) - 1)
        density = motion_density(R, p, H, np.array([blocks[i].t for i in ends]), alone,
                                 MotionDensity(noise.rotation_per_sqrt_second, noise.position_per_sqrt_second))
        rest = np.sqrt(REST_PROCESS_NOISE_SCALE)
        rest_density = MotionDensity(rest * noise.rotation_per_sqrt_second, rest * noise.position_per_sqrt_second)
        judges = determined(H, STEP_JUDGE_GATE) & (
            chi2 <= MISFIT_REDUCED_CHI2 * np.maximum(np.bincount(owner, weights=stack.rows) - 6, 1))
        distrusted = distrusted_sides(steps.lasting, np.array([b.t_samples[0] for b in blocks]),
                                      np.array([b.t_samples[-1] for b in blocks]), owner, R, p, H, judges)
        trusted = np.array([reason is None for reason in distrusted])
        stack.active &= trusted
        solved = _chain(stack, keys, blocks, rotation, position, density, at_rest, rest_density)
        solved = _without_misfits(stack, solved, keys, trusted)
    estimates = _checked_estimates(stack, solved, blocks, keys, static, covariances, gate, noise)
    for estimate, reason in zip(estimates, distrusted):
        if reason is not None:
            estimate.quality, estimate.reason = OUTLIER_REJECTED, reason
    estimates = _continuity_checked(estimates, blocks, at_rest, rig)
    sigmas = None if density is None else np.array([density.rotation, density.position])
    return BatchResult(estimates, account, init, count, solved.iterations, solved.error, sigmas)


def _continuity_checked(estimates, blocks, at_rest, rig):
    """The estimates through the robot's ``ContinuityGate`` in time order, each block the IMU's rest
    test called at rest (``at_rest`` (B,)) counted at the robot's rest speed."""
    continuity = ContinuityGate(rig.robot)
    checked = []
    for estimate, block, rest in zip(estimates, blocks, at_rest):
        if rest:
            continuity.note_rest(block.t_samples[-1] - block.t_samples[0] + 1.0 / rig.rate)
        checked.append(continuity.judge(estimate))
    return checked


def _checked_estimates(stack, solved, blocks, keys, static, covariances, gate, noise):
    """An Estimate per block with its marginal covariance (scaled by max(1, χ²/dof); the static
    pose's with the rig errors' share added, ``rig_error_covariance``) and its quality."""
    unique = stack.unique_keys
    marginals = gtsam.Marginals(solved.linearized, solved.values)
    covariance = {key: marginals.marginalCovariance(key) for key in unique}
    rotation, position = pose_arrays(solved.values, keys)
    chi2, _, _ = stack.normal_equations(rotation, position)
    if static:
        whole = merge_blocks(blocks)
        rig_errors = rig_error_covariance(noise, *rig_error_terms(noise, rotation[0], position[0], whole,
                                                                  stack.epm_moment, stack.up_world))
        reported = [inflated(covariance[unique[0]], chi2.sum(), stack.rows.sum()) + rig_errors] * len(blocks)
        verdict = assess_estimate(chi2.sum(), stack.rows.sum(), np.linalg.inv(reported[0]),
                                  whole.n_configurations, whole.dropped, gate)
        verdicts = [verdict] * len(blocks)
    else:
        reported = [inflated(covariance[key], c, rows) for key, c, rows in zip(keys, chi2, stack.rows)]
        verdicts = [assess_estimate(c, rows, np.linalg.inv(cov), b.n_configurations, b.dropped, gate)
                    for c, rows, cov, b in zip(chi2, stack.rows, reported, blocks)]
        verdicts = [(q, r if active else f"{r}; the chain's poses do not fit the block, its factors were left out of the chain")
                    for (q, r), active in zip(verdicts, stack.active)]
    return [Estimate(t=b.t, rotation=R, position=p, covariance=cov if covariances else None,
                     quality=quality, reason=reason)
            for b, R, p, cov, (quality, reason) in zip(blocks, rotation, position, reported, verdicts)]
