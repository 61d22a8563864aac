"""Real-time localization: a GTSAM fixed-lag smoother over a chain of block poses.

One Pose3 key per block of n samples (n = 1 allowed), the block's factors on it, and a motion
model to the previous key (``SmootherSettings.motion_model``): "imu" (velocity and IMU bias keys,
GTSAM ``CombinedImuFactor``s, each magnetic sample at its IMU-predicted pose, the accelerometer
no longer trusted as pure gravity), "constant_velocity" (velocity keys, each sample at
p + v·(t − t_k), the gravity-direction factor kept), both in ``magfg.estimators.motion``, or
"random_walk" (the block's factors on the key, ``magfg.estimators.graph_factors``, and a between
factor whose noise is given per second, default the paper's Qn); "auto" picks "imu" when the
samples carry gyro readings. A block the IMU says was at rest (``motion.RestDetector``;
``at_rest``) gets a zero-velocity prior and a tight between factor, so a static sensor's
information accumulates over the lag and beyond it (marginalized, not forgotten). Until the
gyro bias is known (``BIAS_SETTLE``) the factor holds the position only, the orientation stays
the gyro's: the rest test cannot yet tell a slow turn (0.4 °/s) from the bias, and holding the
orientation then made the bias key absorb the turn, which drifted the heading by degrees and
the track by up to 14 mm. Once the bias is known the test sees such a turn.
Samples are pushed one at a time; when a block completes, the smoother is updated and the estimate
of the newest key with its marginal covariance is returned — the real-time answer.

No prior pose is needed: until the first fix, blocks are collected and the
``GlobalInitializer``'s anytime search advances by at most its budget per block (a fraction of
the block's duration in compute, ``InitializerSettings.budget_fraction``), so the search never
makes the smoother fall behind the data. While the IMU says the sensor moves (the rest detector on
the newest block), the search runs on the latest ``moving_init_window`` s only, with the window's
motion modelled (``GlobalInitializer.search(moving=True)``), and the graph starts at the end of
that window with the fix's velocity and a weak prior from the fix (``START_PRIOR_SCALE``). If
tracking is lost (the newest blocks fit far worse than the noise model allows, e.g. after a large
unmodelled motion), the smoother restarts the search with the most recent blocks, trying the last
good pose first.

Every estimate is judged before it is returned (``magfg.estimators.quality``): its own
block's χ² at the estimate, and the marginal information (inverse covariance) of the key, whose
covariance includes what the rig's unknown errors leave uncertain: with the IMU, a graph
estimates them as one key (``magfg.estimators.rig_state``, ``estimate_rig_errors``); the other
motion models add the bias they cause over the lag (``rig_error_covariance``).
A key whose own block kept no field reading (all saturated or rejected as outliers) is
carried by the motion prior alone: ``no_data`` or ``outlier_rejected``, never ``ok``.

A young graph starts from the search's pose, which may be degrees off. One Gauss–Newton step per
block then left it converging over seconds while its marginal already claimed millimetres, so
while an IMU graph holds at most ``young_blocks`` blocks each update is followed by
``young_iterations`` updates without new data.

Both the rig-error key and the iterated young graph need the IMU. Without it, a young graph's
pose is held by nothing but its own blocks and the start velocity's prior (the robot's top
speed). Then, on data from an arm that was mis-registered for a second, the key and the
iterations each let it settle on a pose 40 mm off at a σ of 1–3 mm, marked ok (hostile corpus
items 275 and 1883, no gyro); without them, those estimates stayed a poor fit. With the IMU,
such data contradict the chain instead.

With ``SmootherSettings(self_calibrate=True)`` every block key also gets the rig's Hall offset
and EPM moment scales as slowly varying keys (``magfg.estimators.self_calibration``), and
``calibration_state()`` returns their current estimate with σs.
"""

from dataclasses import dataclass, replace

import gtsam
import numpy as np

from magfg.estimators.blocks import BlockBuilder
from magfg.estimators.imu import RunningPreintegration, bias_prior_sigmas, preintegrate, preintegration_params
from magfg.estimators.motion import (REST_PROCESS_NOISE_SCALE, REST_WINDOW, RestDetector, accel_bias_sensitivity,
                                     block_at_rest, compile_kernels, constant_velocity_factor, gyro_bias_sensitivity,
                                     imu_testable, in_block_offsets, moving_block_factor, resolve_motion_model)
from factors.compiled_rows import warm_up_configuration
from factors.gtsam_factors import gravity_factor, noise_model
from magfg.core.estimate import Estimate
from magfg.estimators.graph_factors import block_factors
from magfg.estimators.initializer import GlobalInitializer
from magfg.estimators.noise import graph_noise, rig_error_covariance, rig_error_terms
from magfg.estimators.outliers import SampleScreen
from magfg.estimators.rig_sensitivity import rig_error_information, rig_error_rows
from magfg.estimators.rig_state import KEY_CHARACTER as RIG_KEY_CHARACTER
from magfg.estimators.rig_state import RELINEARIZE_NEVER, RigErrorKey, estimated_columns
from magfg.estimators.quality import (BLOCK_GATE, MAX_REDUCED_CHI2, QualityGate, assess_estimate, inflated,
                                      worst_sigmas)
from magfg.estimators.self_calibration import CalibrationChain, calibrated_block_factors, require_params
from magfg.core.sample import SampleAccount


_EMPTY_IMU_WINDOW = (np.empty((0, 3)), np.empty((0, 3)))  # accel m/s², gyro rad/s (NaN: no reading), sensor frame
WARM_UP_BATCH = 2000  # field points of _compile_kernels' batched call (EPM states broadcast to 2000 × m × 3)
BIAS_SETTLE = 2.0  # s of IMU chain after which the gyro bias counts as estimated (rest detector)
START_PRIOR_SCALE = 10.0  # × the σ of a moving fix, as the first key's prior


@dataclass(frozen=True)
class SmootherSettings:
    lag: float = 2.0  # s of block keys kept in the smoother
    # s: the keys older than the lag are marginalized in steps of this many seconds (every key is held
    # for lag to lag + marginalize_every s; 0: at every update). FixedLagLocalizer._smoother_stamps says why.
    marginalize_every: float = 1.0
    stacked: bool = True  # one vectorized factor per block (else one per configuration)
    with_norm: bool = False  # add the paper's field-norm rows
    robust: str | None = None  # None, "huber" or "cauchy"
    process_noise_scale: float = 1.0  # × the paper's Qn density
    init_window: float = 4.0  # s of most recent blocks given to the initializer
    # s, the same while the IMU says the sensor moves (the window's motion is modelled). 1.2 s since the
    # window's gyro bias is a key (10 mm/s: 36 -> 37 of 40 runs tracked; 5 and 20 mm/s one run more of
    # 20); before, the bias' unmodelled gravity leak, growing as τ³, made longer windows no better.
    moving_init_window: float = 1.2
    lost_reduced_chi2: float = MAX_REDUCED_CHI2  # a block fitting worse than this is an outlier ...
    lost_after: int = 3  # ... and this many in a row mean the track is lost
    relinearize_threshold: float = 1e-3  # m, iSAM2's for positions and the other keys' base (_relinearize_thresholds)
    relinearize_rotation: float = 1e-2  # rad, iSAM2's for orientations
    gate: QualityGate = BLOCK_GATE  # the check of every estimate
    self_calibrate: bool = False  # estimate the Hall offset and EPM moment scales as slowly varying keys
    motion_model: str = "auto"  # "auto", "imu", "constant_velocity" or "random_walk" (magfg.estimators.motion)
    acceleration_density: float = 0.005  # m/s²/√s: the constant-velocity model's velocity random walk
    start_velocity_sigma: float = 0.05  # m/s: prior on the first velocity key of a graph (the robot's max speed)
    rest_velocity_sigma: float = 1e-4  # m/s: the zero-velocity prior of a block at rest
    rest_process_noise_scale: float = REST_PROCESS_NOISE_SCALE  # × the position's random-walk variance at rest
    estimate_rig_errors: bool = True  # IMU, exact model, uncalibrated rig: the rig's errors as a key (rig_state)
    young_blocks: int = 10  # an IMU graph of at most this many blocks is iterated at each update ...
    young_iterations: int = 5  # ... this many extra times (module docstring)


def motion_noise(noise, dt, scale=1.0):
    """Between-factor noise of a random walk over dt seconds, [ω, v] order."""
    dt = max(dt, 1e-6)
    sigmas = np.sqrt(scale * dt) * np.array([noise.rotation_per_sqrt_second] * 3 + [noise.position_per_sqrt_second] * 3)
    return gtsam.noiseModel.Diagonal.Sigmas(sigmas)


class FixedLagLocalizer:
    """Online estimator (``magfg.core.sample.OnlineEstimator``) on a fixed-lag smoother."""

    def __init__(self, rig, epm_moment, block=None, lag=None, settings=None, initializer=None):
        self.rig = rig
        self.epm_moment = np.asarray(epm_moment, dtype=float)
        self.block = rig.block if block is None else int(block)
        if self.block < 1:
            raise ValueError(f"block must be at least 1 sample, got {self.block}")
        settings = settings or SmootherSettings()
        if lag is not None:
            settings = replace(settings, lag=float(lag))
        if settings.lag <= 0:
            raise ValueError(f"lag must be positive seconds, got {settings.lag}")
        if settings.marginalize_every < 0:
            raise ValueError(f"marginalize_every must be 0 or positive seconds, got {settings.marginalize_every}")
        self.settings = settings
        if settings.self_calibrate:
            require_params(rig)
            if settings.with_norm or not settings.stacked:
                raise ValueError("self-calibration uses the stacked field factor without norm rows "
                                 "(stacked=True, with_norm=False)")
        self.noise = graph_noise(rig)
        self.initializer = initializer or GlobalInitializer(rig, self.epm_moment)
        self.account = SampleAccount()
        self.screen = SampleScreen(rig)
        self._builder = BlockBuilder(self.screen, self.account)
        self.status = "searching"
        self.last_init = None  # the latest InitResult
        self.fixes = 0  # number of (re)initializations
        self._pending = []  # blocks waiting for a fix
        self._attempt = None  # the initializer's running ``Search``
        self._attempt_end = None  # s: the time of the newest block in the running attempt's window
        self._seed = None  # the last good pose, tried first when the track is lost
        self.search_budget = self.initializer.block_budget(self.block / rig.rate)  # work units per block
        # The search's spending: blocks it ran on, work units in all and on its costliest block.
        self.search_blocks, self.search_units, self.search_max_units = 0, 0.0, 0.0
        self.motion_model = None  # the resolved model, from the first block ("auto": whether it has gyro readings)
        self.at_rest = None  # the rest detector's verdict on the latest block (None: no IMU readings)
        self._rest = RestDetector(rig.imu)
        self._imu_params = preintegration_params(rig)
        self._preintegration = RunningPreintegration(self._imu_params)  # the IMU steps since the newest key
        self._reset_graph()
        _compile_kernels(rig, self.epm_moment, self._imu_params)

    def _reset_graph(self):
        self._calibration = self._new_calibration_chain()
        self._rig_key = None  # the graph's RigErrorKey, made by its first block that uses it
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self._relinearize_thresholds())
        self._smoother = gtsam.IncrementalFixedLagSmoother(self.settings.lag, params)
        self._key_index = 0
        self._last_key = None
        self._last_t = None
        self._last_pose = None
        self._bad_blocks = 0
        self._keys_in_graph = 0
        self._last_velocity = np.zeros(3)
        self._start_velocity = np.zeros(3)  # m/s world: the first velocity key's initial value (a moving fix's)
        self._start_prior = None  # a moving fix's weak pose prior on the first key (its window is left out of the graph)
        self._bias = gtsam.imuBias.ConstantBias()
        self._last_reading = None  # (t, gyro, accel) of the previous key's sample
        self._preintegration.start(None, self._bias)
        self._imu_window = _EMPTY_IMU_WINDOW  # the latest (accel, gyro) readings, for the rest detector
        self._newest_factors = []
        self._recent = []  # (t, rig_error_terms) of the blocks within the lag: the rig errors' share of the covariance

    def _relinearize_thresholds(self):
        """iSAM2's relinearization threshold per key type and dimension: how far a key may move from
        its linearization point before its factors are linearized again.

        The field rows' second-order error after a move is what matters. For a position move δ at a
        distance r from an EPM it is about 6 (δ/r)² |B|: 5 µT for ``relinearize_threshold`` = 1 mm at
        r = 0.15 m and 20 mT, 5 % of the magnetometer noise. For a turn θ it is |B| θ²/2: 1 µT for
        ``relinearize_rotation`` = 0.01 rad (and θ²/2 = 5·10⁻⁵ on the unit up direction, 5 % of its
        noise), so orientations take a threshold ten times looser; a window whose heading settles by
        a few mrad per sample would otherwise be linearized anew at every update. A velocity key moves
        a block's samples by τ·δv (τ ≤ the block's span), so its threshold is the position's over that
        span (at least a sample interval; with blocks of one sample it enters only the linear
        constant-velocity rows). Biases and calibration keys take ``relinearize_threshold``."""
        threshold, rotation = self.settings.relinearize_threshold, self.settings.relinearize_rotation
        span = max(self.block - 1, 1) / self.rig.rate
        thresholds = gtsam.ISAM2ThresholdMap()
        thresholds.insert(("x", np.r_[np.full(3, rotation), np.full(3, threshold)]))
        for kind, dimension in {"b": 6, "o": 3, "s": len(self.epm_moment)}.items():
            thresholds.insert((kind, np.full(dimension, threshold)))
        thresholds.insert(("v", np.full(3, threshold / span)))
        rig_errors = estimated_columns(self.noise.rig_errors, len(self.epm_moment))
        if len(rig_errors):
            thresholds.insert((RIG_KEY_CHARACTER, np.full(len(rig_errors), RELINEARIZE_NEVER)))
        return thresholds

    def _new_calibration_chain(self):
        """None without self-calibration; else the chain of a fresh graph: from the reported rig at
        the start, from the last estimate after a lost track (``CalibrationChain.restarted``)."""
        if not self.settings.self_calibrate:
            return None
        previous = getattr(self, "_calibration", None)
        if previous is not None and previous.keys is not None:
            return previous.restarted()
        return CalibrationChain(self.rig.self_calibration, len(self.epm_moment))

    def calibration_state(self):
        """The current ``CalibrationState`` (Hall offset, moment scales, σs), or None without
        self-calibration or before the first fix of the current graph."""
        if self._calibration is None or self._calibration.keys is None:
            return None
        return self._calibration.state(self._smoother)

    def rig_error_state(self):
        """{name: (estimate, σ)} of the rig errors the current graph estimates (``magfg.estimators.rig_state``),
        or None when it estimates none."""
        if self._rig_key is None or not self._rig_key.in_graph:
            return None
        return self._rig_key.state(self._smoother)

    def push(self, sample):
        self._builder.add(sample)
        self._preintegration.add(sample.t, sample.gyro, sample.accel)
        if len(self._builder) < self.block:
            return None
        block = self._builder.build()
        if self.motion_model is None:
            self.motion_model = resolve_motion_model(self.settings.motion_model, block.gyro is not None, self.block)
        if self.status != "tracking":
            return self._search(block)
        return self._track(block)

    def _search(self, block):
        """Advance the (re)initialization on its per-block budget: an attempt runs on the window of
        pending blocks at its start, seeded with the last good pose, and resumes at the next block
        until it decides; a fix starts the graph with every block pending by then. An attempt that
        ends without a fix on a window older than this block leaves the rest of the budget to a new
        attempt on the window with this block."""
        self._pending.append(block)
        horizon = block.t - self.settings.init_window
        self._pending = [b for b in self._pending if b.t > horizon]
        self.search_blocks += 1
        spent = 0.0
        result = None
        while result is None or not result.ok:
            if self._attempt is None:
                moving = self._seen_moving(block)
                if moving:
                    self._pending = [b for b in self._pending if b.t > block.t - self.settings.moving_init_window]
                self._attempt = self.initializer.search(self._pending, seed=self._seed, moving=moving, bias=self._bias)
                self._attempt_end = block.t
            if spent > 0 and spent + self._attempt.next_cost > self.search_budget:
                break  # the new attempt starts at the next block
            used = self._attempt.units
            result = self._attempt.advance(self.search_budget - spent)
            spent += self._attempt.units - used
            if result is None:
                break
            self.last_init, self._attempt = result, None
            if not result.ok and self._attempt_end == block.t:
                break  # that window held this block already: wait for new data
        self.search_units += spent
        self.search_max_units = max(self.search_max_units, spent)
        if result is None or not result.ok:
            return None
        pose = gtsam.Pose3(gtsam.Rot3(result.rotation), result.position)
        pending, self._pending = self._pending, []
        if result.velocity is not None:  # the fix is the pose at the end of its window: the graph starts there
            pending = [b for b in pending if b.t >= self._attempt_end]
            self._start_velocity = result.velocity
            # A weak prior from the window (σ × START_PRIOR_SCALE) keeps the first key determined when its own
            # block kept almost no reading, without the window's rig-error-biased fit pulling the track.
            if result.covariance is not None:
                self._start_prior = gtsam.PriorFactorPose3(gtsam.symbol("x", self._key_index), pose,
                                                           gtsam.noiseModel.Gaussian.Covariance(
                                                               START_PRIOR_SCALE ** 2 * result.covariance))
        self.status = "tracking"
        self.fixes += 1
        # All pending blocks go in one update: with small blocks a single key alone can be
        # unobservable (one configuration), the chain of them is not.
        return self._add_blocks(pending, pose)

    def _track(self, block):
        estimate = self._add_blocks([block], self._last_pose)
        if self._newest_chi2 / max(self._newest_rows, 1) > self.settings.lost_reduced_chi2:
            self._bad_blocks += 1
        else:
            self._bad_blocks = 0
            self._seed = self._last_pose  # the last good pose: a re-initialization tries it first
        if self._bad_blocks >= self.settings.lost_after:
            self.status = "lost"
            self._reset_graph()
            return None
        return estimate

    def _add_blocks(self, blocks, initial_pose):
        """Add one key per block, chained to the previous one; return the newest estimate."""
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps = {}
        for block in blocks:
            initial_pose = self._add_block(block, graph, values, stamps, initial_pose)
        self._smoother.update(graph, values, self._smoother_stamps(stamps))
        self._converge_young_graph()
        self._last_pose = self._smoother.calculateEstimatePose3(self._last_key)
        if self.motion_model != "random_walk":
            self._last_velocity = np.asarray(self._smoother.calculateEstimateVector(self._velocity_key(self._last_key)))
        if self.motion_model == "imu":
            self._bias = self._smoother.calculateEstimateConstantBias(self._bias_key(self._last_key))
        if self._calibration is not None:
            self._calibration.update_guess(self._smoother)
        if self.motion_model == "imu":  # the next block's IMU steps, about this bias, as its samples arrive
            self._preintegration.start(self._last_reading, self._bias)
        self._newest_chi2, self._newest_rows = self._own_chi2()
        covariance = inflated(np.asarray(self._smoother.marginalCovariance(self._last_key)),
                              self._newest_chi2, self._newest_rows)
        if self._rig_key is None:  # the rig errors are no key of this graph: add the bias they cause
            rotation, position = self._last_pose.rotation().matrix(), np.asarray(self._last_pose.translation())
            self._recent = [(t, terms) for t, terms in self._recent if t > self._last_t - self.settings.lag]
            self._recent += [(b.t, rig_error_terms(self.noise, rotation, position, b, self.epm_moment,
                                                   self.rig.up_world)) for b in blocks]
            covariance = covariance + rig_error_covariance(self.noise,
                                                           *map(sum, zip(*(terms for _, terms in self._recent))))
        newest = blocks[-1]
        quality, reason = assess_estimate(self._newest_chi2, self._newest_rows, _information(covariance),
                                          newest.n_configurations, newest.dropped, self.settings.gate)
        return Estimate(t=self._last_t, rotation=self._last_pose.rotation().matrix(),
                        position=np.asarray(self._last_pose.translation()), covariance=covariance,
                        quality=quality, reason=reason)

    def _smoother_stamps(self, stamps):
        """The keys' timestamps (s) for the fixed-lag smoother: floored to multiples of
        ``marginalize_every``, so that keys leave the lag in steps of that many seconds, not one at
        every update. An update that marginalizes orders the Bayes tree with the marginalized keys
        first and the others in any order (GTSAM's IncrementalFixedLagSmoother), which leaves the
        newest key away from the root; the next updates then re-eliminate most of the tree, and
        iSAM2 linearizes every factor anew (its batch step) at update after update (GTSAM issues
        #1638, #1935). Measured on the observer study's quick smoother runs (6 per block size,
        no gyro): python linearizations at every update / in steps of 1 s: 50,363 / 7,680 for
        blocks of one sample (100 keys in the lag), 20,976 / 3,370 for blocks of 20; the final
        errors the same to 10 µm."""
        step = self.settings.marginalize_every
        if step <= 0:
            return stamps
        return {key: step * np.floor(t / step) for key, t in stamps.items()}

    def _add_block(self, block, graph, values, stamps, initial_pose):
        """Add the block's key(s), its factors and its motion factors to the previous key to the
        update; return the initial pose guess of the next block's key."""
        index = self._key_index
        key, velocity_key, bias_key = (gtsam.symbol(c, index) for c in "xvb")
        self._key_index += 1
        self._keys_in_graph += 1
        model, previous, dt = self.motion_model, self._last_key, None if self._last_key is None else block.t - self._last_t
        self.at_rest = self._rest_verdict(block)
        tighten = bool(self.at_rest) and model != "random_walk"  # today's model stays as it was
        moving_field = model != "random_walk" and self._calibration is None
        # an IMU link needs this block's readings and the previous key's; else the block is bridged at constant velocity
        imu_link = model == "imu" and block.imu_ok and (previous is None or self._last_reading is not None)
        if self._calibration is not None:
            keys = (key,) + self._calibration.add(index, block.t, graph, values, stamps)
            factors = calibrated_block_factors(keys, block, self.epm_moment, self.noise, self.rig.up_world,
                                               field_model=self.rig.field_model, robust=self.settings.robust)
            if model == "imu":  # the accelerometer measures specific force: the IMU factors carry it
                factors = factors[:1] if block.n_configurations else []
        elif not moving_field:
            factors = block_factors(key, block, self.epm_moment, self.noise, self.rig.up_world,
                                    field_model=self.rig.field_model, stacked=self.settings.stacked,
                                    with_norm=self.settings.with_norm, robust=self.settings.robust)
        else:
            factors = []
            if block.n_configurations:
                offsets = in_block_offsets(block, self.rig.gravity_world, self._bias, with_imu=imu_link)
                sigmas = noise_model(self.noise.field_sigmas(block.mag).ravel(), self.settings.robust)
                # the offsets follow the chain's bias estimate after the block is added (gyro: first order,
                # accelerometer: exactly); a graph's first block has no chain to estimate it (there the key
                # would only loosen the pose)
                bias_sensitivity = ((bias_key, *gyro_bias_sensitivity(block, self._bias), self._bias,
                                     accel_bias_sensitivity(block, self._bias))
                                    if imu_link and previous is not None else None)
                factors.append(moving_block_factor(key, velocity_key, block, offsets, self.epm_moment, sigmas,
                                                   self.rig.field_model, self._rig_errors(block, index, initial_pose),
                                                   bias_sensitivity))
            # the accelerometer as gravity: without IMU factors, or on a graph's first key unless it is
            # seen moving (no IMU factor holds its readings yet; the initializer assumed rest too)
            if block.accel_count and (not imu_link or (previous is None and self.at_rest is not False)):
                sigma = self.noise.gravity / np.sqrt(block.accel_count)
                factors.append(gravity_factor(key, block.up_sensor, self.rig.up_world, noise_model([sigma] * 3)))
        self._newest_factors = factors
        for factor in factors:
            graph.add(factor)
        velocity = self._last_velocity
        if model != "random_walk":
            if previous is None:
                graph.add(gtsam.PriorFactorVector(velocity_key, np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(
                    3, self.settings.start_velocity_sigma)))
                velocity = self._start_velocity
                if self._start_prior is not None:
                    graph.add(self._start_prior)
            if model == "imu" and previous is None:
                sigmas = bias_prior_sigmas(self.rig, self.rig.error_budget(self.rig.factor_graph.assumed_errors).accel_bias)
                graph.add(gtsam.PriorFactorConstantBias(bias_key, self._bias, gtsam.noiseModel.Diagonal.Sigmas(
                    np.maximum(sigmas, 1e-4))))
            elif imu_link:
                last_t, last_gyro, last_accel = self._last_reading
                pim = self._preintegration.take(last_t, block.t, self._bias)
                if pim is None:  # this block's samples were not integrated as they came (after a search)
                    pim = preintegrate(self._imu_params, np.concatenate([[last_t], block.t_samples]),
                                       np.vstack([last_gyro, block.gyro]), np.vstack([last_accel, block.accel]),
                                       last_t, block.t, self._bias)
                graph.add(gtsam.CombinedImuFactor(previous, self._velocity_key(previous), key, velocity_key,
                                                  self._bias_key(previous), bias_key, pim))
                state = pim.predict(gtsam.NavState(initial_pose.rotation(), initial_pose.translation(), velocity),
                                    self._bias)
                initial_pose, velocity = state.pose(), np.asarray(state.velocity())
            elif previous is not None:  # constant velocity
                if model == "imu":  # a block the IMU cannot bridge: the bias key follows its random walk
                    walk = np.sqrt(dt) * np.concatenate([np.full(3, self.rig.imu.accel_bias_random_walk),
                                                         np.full(3, self.rig.imu.gyro_bias_random_walk)])
                    graph.add(gtsam.BetweenFactorConstantBias(self._bias_key(previous), bias_key,
                                                              gtsam.imuBias.ConstantBias(),
                                                              gtsam.noiseModel.Diagonal.Sigmas(walk)))
                rotation = motion_noise(self.noise, dt, self.settings.process_noise_scale).sigmas()[:3]
                position = np.sqrt(self.settings.process_noise_scale * dt * self.noise.position_per_sqrt_second ** 2
                                   + self.settings.acceleration_density ** 2 * dt ** 3 / 3.0)
                graph.add(constant_velocity_factor(previous, self._velocity_key(previous), key, dt,
                                                   np.concatenate([rotation, [position] * 3])))
                graph.add(gtsam.BetweenFactorVector(self._velocity_key(previous), velocity_key, np.zeros(3),
                                                     gtsam.noiseModel.Isotropic.Sigma(
                                                         3, self.settings.acceleration_density * np.sqrt(dt))))
                initial_pose = gtsam.Pose3(initial_pose.rotation(), np.asarray(initial_pose.translation()) + velocity * dt)
            if tighten:
                graph.add(gtsam.PriorFactorVector(velocity_key, np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(
                    3, self.settings.rest_velocity_sigma)))
            values.insert(velocity_key, velocity)
            stamps[velocity_key] = block.t
            if model == "imu":
                # by keyword (here and for the pose): pybind tries Values.insert's 46 overloads in turn, and a
                # ConstantBias given positionally meets 43 others' conversions first (67 µs; a Pose3 14 µs),
                # by keyword only their argument names (21 µs; 6 µs)
                values.insert(bias_key, constant_bias=self._bias)
                stamps[bias_key] = block.t
        if previous is not None and (model == "random_walk" or tighten):
            sigmas = motion_noise(self.noise, dt, self.settings.process_noise_scale).sigmas()
            if tighten:  # the position held; the orientation too once the gyro bias is known (module docstring)
                sigmas[3 if self._bias_unknown() else 0:] *= np.sqrt(self.settings.rest_process_noise_scale)
            graph.add(gtsam.BetweenFactorPose3(previous, key, gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
        values.insert(key, pose3=initial_pose)
        stamps[key] = block.t
        if self._rig_key is not None:
            self._rig_key.add(graph, values, stamps, block.t)
        self._last_key, self._last_t = key, block.t
        self._last_velocity = velocity
        self._last_reading = (block.t_samples[-1], block.gyro[-1], block.accel[-1]) if block.imu_ok else None
        return initial_pose

    def _rig_errors(self, block, index, pose):
        """(key, J_θ) of the graph's rig-error key for a moving block's factor near ``pose``, or None
        when this smoother does not estimate them; makes the key on first use."""
        exact_model = self.rig.factor_graph.model_relative_error[self.rig.epm.field_model] == 0.0
        if not (self.settings.estimate_rig_errors and self.motion_model == "imu" and exact_model
                and self.rig.calibration is None):
            return None
        if self._rig_key is None:
            self._rig_key = RigErrorKey.for_budget(self.noise.rig_errors, len(self.epm_moment), index)
            if self._rig_key is None:
                return None
        return self._rig_key.key, self._rig_key.rows(pose, block, self.epm_moment)

    def _converge_young_graph(self):
        """Iterate the update of a young graph (module docstring): iSAM2 relinearizes what moved beyond
        its threshold and solves again. (Stopping once the newest pose settled measured worse: the
        velocity and bias keys settle later.)"""
        if self.motion_model == "imu" and self._keys_in_graph <= self.settings.young_blocks:
            for _ in range(self.settings.young_iterations):
                self._smoother.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {})

    def _seen_moving(self, block):
        """Whether the block's own IMU readings say the sensor moved (how the search models its window)."""
        return self.motion_model != "random_walk" and block_at_rest(self._rest, block, self._bias.gyroscope()) is False

    def _rest_verdict(self, block):
        """The rest detector on the latest ``REST_WINDOW`` (at least a block's) samples' IMU readings."""
        if not imu_testable(block):
            self._imu_window = _EMPTY_IMU_WINDOW
            return None
        gyro = block.gyro if block.gyro is not None else np.full_like(block.accel, np.nan)
        keep = max(REST_WINDOW, self.block)
        self._imu_window = tuple(new[-keep:] if len(new) >= keep else np.concatenate([old, new])[-keep:]
                                 for old, new in zip(self._imu_window, (block.accel, gyro)))
        accel, gyro = self._imu_window
        gyro = None if np.isnan(gyro).any() else gyro  # a block without gyro readings in the window
        return self._rest.at_rest(accel, gyro, self._bias.gyroscope(), bias_known=not self._bias_unknown())

    def _bias_unknown(self):
        """Whether the graph's IMU chain is younger than BIAS_SETTLE (its gyro bias still the prior's)."""
        return self._keys_in_graph * self.block / self.rig.rate <= BIAS_SETTLE

    @staticmethod
    def _velocity_key(pose_key):
        return gtsam.symbol("v", gtsam.Symbol(pose_key).index())

    @staticmethod
    def _bias_key(pose_key):
        return gtsam.symbol("b", gtsam.Symbol(pose_key).index())

    def _own_chi2(self):
        """(χ², rows) of the newest block's own factors at the smoother's current estimate (all its
        keys: building a Values of the block's keys by hand costs more, a ConstantBias insert alone
        0.17 ms in GTSAM's Python overloads)."""
        values = self._smoother.calculateEstimate()
        rows = sum(f.dim() for f in self._newest_factors)
        return 2.0 * sum(f.error(values) for f in self._newest_factors), rows


def _compile_kernels(rig, epm_moment, imu_params):
    """Run the numba kernels of a block update and of the search once on a dummy configuration, for the
    argument types they get there, so that their compilation (seconds, on the first run after an
    install; cached on disk after it) happens here and not in the first block of a live session.
    ``imu_params``: the localizer's own preintegration parameters."""
    far, axis = warm_up_configuration(len(epm_moment))
    rig_error_information(np.eye(3), np.zeros(3), far, axis, epm_moment, np.ones((1, 3)))
    rig_error_rows(np.eye(3), np.zeros(3), far, axis, epm_moment)
    # one point, and the initializer's batches: EPM states broadcast over more than the cylinder's
    # copy limit (factors.cylinder: 10,000 entries) go to its kernel as read-only views
    for points in (1, WARM_UP_BATCH):
        rig.field_model(np.zeros((points, 3)), far, axis, epm_moment)
    compile_kernels(rig.field_model, far[0], axis[0], epm_moment, rig.gravity_world)
    preintegrate(imu_params, np.array([0.0, 0.02]), np.zeros((2, 3)), np.tile([0.0, 0.0, 9.81], (2, 1)), 0.0, 0.02)
    worst_sigmas(np.eye(6), BLOCK_GATE)


def _information(covariance):
    """Inverse of a (6, 6) covariance; an unusable one (singular, non-finite) gives zero information."""
    try:
        information = np.linalg.inv(covariance)
    except np.linalg.LinAlgError:
        return np.zeros((6, 6))
    return information if np.all(np.isfinite(information)) else np.zeros((6, 6))
