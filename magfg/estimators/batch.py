"""Offline refinement: every block of a recording in one Levenberg–Marquardt solve.

The pose chain is the smoother's (one key per block, random-walk between factors). A
recording declared static is the chain's limit of zero process noise: every block's
factors on one pose, the exact maximum-likelihood solution for a sensor that did not move. The chain starts from a global fix on the first blocks (no prior),
found by ``GlobalInitializer`` on the first block, then on a growing window (at most
``init_window`` seconds of the latest blocks) until it succeeds.
"""

from dataclasses import dataclass

import gtsam
import numpy as np

from magfg.estimators.blocks import blocks_of
from magfg.core.estimate import Estimate
from magfg.estimators.graph_factors import block_factors
from magfg.estimators.initializer import GlobalInitializer
from magfg.estimators.noise import graph_noise
from magfg.core.sample import SampleAccount
from magfg.estimators.smoother import motion_noise
from magfg.estimators.solve import levenberg_marquardt

@dataclass
class BatchResult:
    estimates: list  # Estimate per block, smoothed over the whole recording
    account: SampleAccount
    init: object  # the InitResult of the fix
    init_blocks: int  # blocks the fix needed
    iterations: int
    final_error: float  # 0.5 Σ whitened residual²


def batch_refine(recording, rig, block=None, static=False, stacked=True, with_norm=False, robust=None,
                 init_window=4.0, covariances=True, process_noise_scale=1.0, initializer=None):
    """Smoothed pose and covariance for every block of ``recording``.

    Raises ValueError naming the reason when no fix can be found in the whole recording.
    """
    block = rig.block if block is None else int(block)
    account = SampleAccount()
    blocks = blocks_of(recording, block, account)
    if not blocks:
        raise ValueError(f"the recording has {recording.n_samples} samples, fewer than one block of {block}")
    initializer = initializer or GlobalInitializer(rig, recording.epm_moment)
    noise = graph_noise(rig)
    window = max(1, int(round(init_window * rig.rate / block)))  # blocks, as the smoother's search
    for count in range(1, len(blocks) + 1):
        init = initializer.solve(blocks[max(0, count - window):count])
        if init.ok:
            break
    if not init.ok:
        raise ValueError(f"no pose fix anywhere in the recording: {init.reason}")
    fix = gtsam.Pose3(gtsam.Rot3(init.rotation), init.position)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    keys = [gtsam.symbol("x", 0 if static else i) for i in range(len(blocks))]
    for i, (key, b) in enumerate(zip(keys, blocks)):
        for factor in block_factors(key, b, recording.epm_moment, noise, rig.up_world, stacked, with_norm, robust):
            graph.add(factor)
        if static:
            continue
        if i:
            graph.add(gtsam.BetweenFactorPose3(keys[i - 1], key, gtsam.Pose3(),
                                               motion_noise(noise, b.t - blocks[i - 1].t, process_noise_scale)))
        values.insert(key, fix)
    if static:
        values.insert(keys[0], fix)
    solved = levenberg_marquardt(graph, values)
    result = solved.values
    marginals = gtsam.Marginals(solved.linearized, result) if covariances else None
    estimates = []
    covariance = {}
    for key, b in zip(keys, blocks):
        pose = result.atPose3(key)
        if covariances and key not in covariance:
            covariance[key] = marginals.marginalCovariance(key)
        estimates.append(Estimate(t=b.t, rotation=pose.rotation().matrix(), position=np.asarray(pose.translation()),
                                  covariance=covariance.get(key)))
    return BatchResult(estimates, account, init, count, solved.iterations, solved.error)
