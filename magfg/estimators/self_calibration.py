"""The self-calibrating smoother's rig variables: Hall offset and EPM moment scales per block.

Each block key x_k of the fixed-lag smoother gets two calibration keys with the same
timestamp, so the window marginalizes them together with the pose: o_k, the Hall offset
(Vector3, T, sensor frame; reading = field + o), and s_k, the moment scales (Vector m,
dimensionless; true moment = s_j × reported moment). The first pair carries a prior (the
rig file's [self_calibration] σs around the reported rig, or a carried-over state after a
restart); each later pair is joined to the previous one by GTSAM's BetweenFactorVector, a
random walk with the rig file's densities per √s.

One pair per block, not one per N blocks: a pair shared by N blocks must have its
timestamp moved forward with each block (or it leaves the window while still in use),
and that re-orders iSAM2's tree: it measured slower per update than a pair per block
(block updates 3.3 against 2.7 ms median, N = 5 blocks, loaded 2-core machine), and a
piecewise-constant drift is no better a model than a random walk sampled per block.

What the data determine (benchmarks/bench_self_calibration.py; static sensor, noise only,
the data alone): within one 2 s window the moment scales and the position trade off — with
the pose unknown the scales' σ grows from 0.02 to 0.12 % and the position's from 0.01 to
0.06 mm, the offset's from 0.8 to 3.4 µT — so the priors and the random walk are what keep
a window well-posed; over 30 s of EPM motion they separate (0.004 %, 0.09 µT, 0.003 mm).
Under the realistic error budget the variables also absorb rig errors they do not model:
Hall gain and misalignment times the field look like an offset of tens of µT, EPM
registration like a moment scale. The pose gains from it, but the state is then an
effective calibration, off the physical offset and scales by many of its σs.

The block's field factor is ``factors.gtsam_factors.calibrated_block_factor`` on (x_k, o_k, s_k).
"""

from dataclasses import dataclass

import gtsam
import numpy as np

from factors.gtsam_factors import calibrated_block_factor, gravity_factor, noise_model


@dataclass(frozen=True)
class CalibrationState:
    """The smoother's estimate of the rig at time t (s): Hall offset (3,) T, sensor frame, and
    moment scales (m,), each with its marginal σ."""

    t: float
    hall_offset: np.ndarray
    hall_offset_sigma: np.ndarray
    moment_scale: np.ndarray
    moment_scale_sigma: np.ndarray

    def summary_lines(self):
        """Human-readable lines (µT and %)."""
        offset = ", ".join(f"{1e6 * v:+.1f} ± {1e6 * s:.1f}" for v, s in zip(self.hall_offset, self.hall_offset_sigma))
        scales = ", ".join(f"{100 * (v - 1):+.2f} ± {100 * s:.2f} %"
                           for v, s in zip(self.moment_scale, self.moment_scale_sigma))
        return [f"self-calibration at t = {self.t:.2f} s: Hall offset (x, y, z) [{offset}] µT",
                f"  EPM moment scale − 1: [{scales}]"]


def require_params(rig):
    """The rig's [self_calibration] parameters; a rig file without them is a ValueError naming the section."""
    if rig.self_calibration is None:
        raise ValueError("self-calibration needs the rig file's [self_calibration] section "
                         "(moment_scale_prior, hall_offset_prior, moment_scale_drift, hall_offset_drift)")
    return rig.self_calibration


class CalibrationChain:
    """The calibration keys of one smoother graph: a prior on the first pair, random walks after."""

    def __init__(self, params, n_epms, start=None):
        """start: a ``CalibrationState`` to begin from (after a restart), else the reported rig
        (offset 0, scales 1) with the rig file's prior σs."""
        self.params = params
        self.n_epms = int(n_epms)
        if start is None:
            self._prior = (np.zeros(3), np.full(3, params.hall_offset_prior),
                           np.ones(self.n_epms), np.full(self.n_epms, params.moment_scale_prior))
        else:
            self._prior = (start.hall_offset, start.hall_offset_sigma, start.moment_scale, start.moment_scale_sigma)
        self.guess = (self._prior[0].copy(), self._prior[2].copy())  # initial values of new keys
        self.keys = None  # (offset key, scale key) of the newest pair
        self._t = None

    def add(self, index, t, graph, values, stamps):
        """Add the pair of block ``index`` at time t (s) to graph, values and stamps; return its keys."""
        keys = (gtsam.symbol("o", index), gtsam.symbol("s", index))
        if self.keys is None:
            offset, offset_sigma, scale, scale_sigma = self._prior
            graph.add(gtsam.PriorFactorVector(keys[0], offset, gtsam.noiseModel.Diagonal.Sigmas(offset_sigma)))
            graph.add(gtsam.PriorFactorVector(keys[1], scale, gtsam.noiseModel.Diagonal.Sigmas(scale_sigma)))
        else:
            root_dt = np.sqrt(max(t - self._t, 1e-6))
            densities = (self.params.hall_offset_drift, self.params.moment_scale_drift)
            for previous, key, density, dim in zip(self.keys, keys, densities, (3, self.n_epms)):
                noise = gtsam.noiseModel.Isotropic.Sigma(dim, density * root_dt)
                graph.add(gtsam.BetweenFactorVector(previous, key, np.zeros(dim), noise))
        for key, guess in zip(keys, self.guess):
            values.insert(key, guess)
            stamps[key] = t
        self.keys, self._t = keys, t
        return keys

    def restarted(self):
        """A chain for a fresh graph that starts from this one's latest estimate with the rig file's
        prior σs: a lost track may be the rig's own change, so only the mean is carried over."""
        offset, scale = self.guess
        start = CalibrationState(self._t, offset, np.full(3, self.params.hall_offset_prior),
                                 scale, np.full(self.n_epms, self.params.moment_scale_prior))
        return CalibrationChain(self.params, self.n_epms, start)

    def update_guess(self, smoother):
        """Take the smoother's current estimate of the newest pair as the next keys' initial values."""
        self.guess = tuple(np.asarray(smoother.calculateEstimateVector(key)) for key in self.keys)

    def state(self, smoother):
        """The newest pair's estimate and marginal σs (``CalibrationState``)."""
        offset_sigma, scale_sigma = (np.sqrt(np.diag(np.asarray(smoother.marginalCovariance(key)))) for key in self.keys)
        return CalibrationState(self._t, self.guess[0], offset_sigma, self.guess[1], scale_sigma)


def calibrated_block_factors(keys, block, epm_moment, noise, up_world, *, field_model, robust=None):
    """The factors of ``block`` (a ``magfg.estimators.blocks.Block``) on keys (pose, offset, scales):
    the calibrated stacked field factor and the gravity factor (as ``graph_factors.block_factors``)."""
    factors = []
    if block.n_configurations:
        sigmas = noise.field_sigmas(block.mag).ravel()
        factors.append(calibrated_block_factor(*keys, block.mag, block.epm_position, block.epm_axis, epm_moment,
                                               noise_model(sigmas, robust), field_model))
    if block.accel_count:
        sigma = noise.gravity / np.sqrt(block.accel_count)
        factors.append(gravity_factor(keys[0], block.up_sensor, up_world, noise_model([sigma] * 3)))
    return factors
