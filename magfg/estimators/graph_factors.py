"""The factors of one block of samples on one Pose3 key."""

import numpy as np

from factors.gtsam_factors import (
    field_factor,
    field_norm_factor,
    gravity_factor,
    noise_model,
    stacked_block_factor,
)


def block_factors(key, block, epm_moment, noise, up_world, *, field_model, stacked=True, with_norm=False, robust=None):
    """Factors of ``block`` (a ``magfg.estimators.blocks.Block``) on ``key``.

    field_model: the EPMs' world-frame field model (``Rig.field_model``);

    stacked: one vectorized factor for all configurations (else one per configuration);
    with_norm: add the field-norm rows (the paper's h includes them; they repeat
    information already in the field vector, so the statistically exact graph leaves them out);
    robust: None, "huber" or "cauchy" on the magnetic rows.
    """
    factors = []
    k = block.n_configurations
    if k:
        sigmas = noise.field_sigmas(block.mag)  # (k, 3); the norm's σ is that of one axis
        if stacked:
            rows = np.concatenate(([sigmas[:, 0]] if with_norm else []) + [sigmas.ravel()])
            factors.append(stacked_block_factor(key, block.mag, block.epm_position, block.epm_axis, epm_moment,
                                                noise_model(rows, robust), with_norm, field_model))
        else:
            for i in range(k):
                if with_norm:
                    factors.append(field_norm_factor(key, np.linalg.norm(block.mag[i]), block.epm_position[i],
                                                     block.epm_axis[i], epm_moment, noise_model(sigmas[i, :1], robust), field_model))
                factors.append(field_factor(key, block.mag[i], block.epm_position[i], block.epm_axis[i],
                                            epm_moment, noise_model(sigmas[i], robust), field_model))
    if block.accel_count:
        sigma = noise.gravity / np.sqrt(block.accel_count)
        factors.append(gravity_factor(key, block.up_sensor, up_world, noise_model([sigma] * 3)))
    return factors
