"""Real-time localization: a GTSAM fixed-lag smoother over a chain of block poses.

One Pose3 key per block of n samples (n = 1 allowed), the block's factors on it
(``magfg.estimators.graph_factors``), and a between factor to the previous key for a random-walk
motion model whose noise is given per second (default: the paper's Qn). Samples are
pushed one at a time; when a block completes, the smoother is updated and the estimate
of the newest key with its marginal covariance is returned — the real-time answer.

No prior pose is needed: until the first fix, blocks are collected and the
``GlobalInitializer``'s anytime search advances by at most its budget per block (a fraction of
the block's duration in compute, ``InitializerSettings.budget_fraction``), so the search never
makes the smoother fall behind the data. If tracking is lost (the newest blocks fit far worse
than the noise model allows, e.g. after a large unmodelled motion), the smoother restarts the
search with the most recent blocks, trying the last good pose first.

Every estimate is judged before it is returned (``magfg.estimators.quality``): its own
block's χ² at the estimate, and the marginal information (inverse covariance) of the key, whose
covariance includes the bias the rig's unknown errors cause over the lag (``rig_error_covariance``).
A key whose own block kept no field reading (all saturated or rejected as outliers) is
carried by the motion prior alone: ``no_data`` or ``outlier_rejected``, never ``ok``.

With ``SmootherSettings(self_calibrate=True)`` every block key also gets the rig's Hall offset
and EPM moment scales as slowly varying keys (``magfg.estimators.self_calibration``), and
``calibration_state()`` returns their current estimate with σs.
"""

from dataclasses import dataclass, replace

import gtsam
import numpy as np

from magfg.estimators.blocks import BlockBuilder
from magfg.core.estimate import Estimate
from magfg.estimators.graph_factors import block_factors
from magfg.estimators.initializer import GlobalInitializer
from magfg.estimators.noise import graph_noise, rig_error_covariance, rig_error_terms
from magfg.estimators.outliers import SampleScreen
from magfg.estimators.quality import BLOCK_GATE, MAX_REDUCED_CHI2, QualityGate, assess_estimate, inflated
from magfg.estimators.self_calibration import CalibrationChain, calibrated_block_factors, require_params
from magfg.core.sample import SampleAccount


@dataclass(frozen=True)
class SmootherSettings:
    lag: float = 2.0  # s of block keys kept in the smoother
    stacked: bool = True  # one vectorized factor per block (else one per configuration)
    with_norm: bool = False  # add the paper's field-norm rows
    robust: str | None = None  # None, "huber" or "cauchy"
    process_noise_scale: float = 1.0  # × the paper's Qn density
    init_window: float = 4.0  # s of most recent blocks given to the initializer
    lost_reduced_chi2: float = MAX_REDUCED_CHI2  # a block fitting worse than this is an outlier ...
    lost_after: int = 3  # ... and this many in a row mean the track is lost
    relinearize_threshold: float = 1e-3  # rad / m, iSAM2
    gate: QualityGate = BLOCK_GATE  # the check of every estimate
    self_calibrate: bool = False  # estimate the Hall offset and EPM moment scales as slowly varying keys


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
        self._seed = None  # the last good pose, tried first when the track is lost
        self.search_budget = self.initializer.block_budget(self.block / rig.rate)  # work units per block
        # The search's spending: blocks it ran on, work units in all and on its costliest block.
        self.search_blocks, self.search_units, self.search_max_units = 0, 0.0, 0.0
        self._reset_graph()

    def _reset_graph(self):
        self._calibration = self._new_calibration_chain()
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.settings.relinearize_threshold)
        self._smoother = gtsam.IncrementalFixedLagSmoother(self.settings.lag, params)
        self._key_index = 0
        self._last_key = None
        self._last_t = None
        self._last_pose = None
        self._bad_blocks = 0
        self._newest_factors = []
        self._recent = []  # (t, rig_error_terms) of the blocks within the lag: the rig errors' share of the covariance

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

    def push(self, sample):
        self._builder.add(sample)
        if len(self._builder) < self.block:
            return None
        block = self._builder.build()
        if self.status != "tracking":
            return self._search(block)
        return self._track(block)

    def _search(self, block):
        """Advance the (re)initialization on its per-block budget: an attempt runs on the window of
        pending blocks at its start, seeded with the last good pose, and resumes at the next block
        until it decides; a fix starts the graph with every block pending by then."""
        self._pending.append(block)
        horizon = block.t - self.settings.init_window
        self._pending = [b for b in self._pending if b.t > horizon]
        if self._attempt is None:
            self._attempt = self.initializer.search(self._pending, seed=self._seed)
        used = self._attempt.units
        result = self._attempt.advance(self.search_budget)
        spent = self._attempt.units - used
        self.search_blocks += 1
        self.search_units += spent
        self.search_max_units = max(self.search_max_units, spent)
        if result is None:
            return None
        self.last_init, self._attempt = result, None
        if not result.ok:
            return None
        pose = gtsam.Pose3(gtsam.Rot3(result.rotation), result.position)
        pending, self._pending = self._pending, []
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
            key = gtsam.symbol("x", self._key_index)
            self._key_index += 1
            if self._calibration is None:
                self._newest_factors = block_factors(key, block, self.epm_moment, self.noise, self.rig.up_world,
                                                     field_model=self.rig.field_model, stacked=self.settings.stacked,
                                                     with_norm=self.settings.with_norm, robust=self.settings.robust)
            else:
                keys = (key,) + self._calibration.add(self._key_index - 1, block.t, graph, values, stamps)
                self._newest_factors = calibrated_block_factors(keys, block, self.epm_moment, self.noise,
                                                                self.rig.up_world, field_model=self.rig.field_model,
                                                                robust=self.settings.robust)
            for factor in self._newest_factors:
                graph.add(factor)
            if self._last_key is not None:
                noise = motion_noise(self.noise, block.t - self._last_t, self.settings.process_noise_scale)
                graph.add(gtsam.BetweenFactorPose3(self._last_key, key, gtsam.Pose3(), noise))
            values.insert(key, initial_pose)
            stamps[key] = block.t
            self._last_key, self._last_t = key, block.t
        self._smoother.update(graph, values, stamps)
        self._last_pose = self._smoother.calculateEstimatePose3(self._last_key)
        if self._calibration is not None:
            self._calibration.update_guess(self._smoother)
        self._newest_chi2, self._newest_rows = self._own_chi2()
        covariance = inflated(np.asarray(self._smoother.marginalCovariance(self._last_key)),
                              self._newest_chi2, self._newest_rows)
        rotation, position = self._last_pose.rotation().matrix(), np.asarray(self._last_pose.translation())
        self._recent = [(t, terms) for t, terms in self._recent if t > self._last_t - self.settings.lag]
        self._recent += [(b.t, rig_error_terms(self.noise, rotation, position, b, self.epm_moment, self.rig.up_world))
                         for b in blocks]
        covariance = covariance + rig_error_covariance(self.noise, *map(sum, zip(*(terms for _, terms in self._recent))))
        newest = blocks[-1]
        quality, reason = assess_estimate(self._newest_chi2, self._newest_rows, _information(covariance),
                                          newest.n_configurations, newest.dropped, self.settings.gate)
        return Estimate(t=self._last_t, rotation=self._last_pose.rotation().matrix(),
                        position=np.asarray(self._last_pose.translation()), covariance=covariance,
                        quality=quality, reason=reason)

    def _own_chi2(self):
        """(χ², rows) of the newest block's own factors at its current estimate."""
        values = gtsam.Values()
        values.insert(self._last_key, self._last_pose)
        if self._calibration is not None:
            for key, value in zip(self._calibration.keys, self._calibration.guess):
                values.insert(key, value)
        rows = sum(f.dim() for f in self._newest_factors)
        return 2.0 * sum(f.error(values) for f in self._newest_factors), rows


def _information(covariance):
    """Inverse of a (6, 6) covariance; an unusable one (singular, non-finite) gives zero information."""
    try:
        information = np.linalg.inv(covariance)
    except np.linalg.LinAlgError:
        return np.zeros((6, 6))
    return information if np.all(np.isfinite(information)) else np.zeros((6, 6))
