"""Sets of n EPM configurations for the analytic studies (observability, conditioning).

Two models, both on the rig's EPM motion planes:
- ``path``: n consecutive 50 Hz samples of one random EPM path (``random_epm_paths``),
  what one EKF block of n samples sees;
- ``independent``: n configurations drawn independently, each EPM centre uniform on its
  plane square and its magnetisation axis uniform on the sphere.
Positions (..., n, m, 3) in m and unit axes (..., n, m, 3), world frame.

The observer studies' ``--paths`` picks the model of a simulated run's EPM configurations,
one per sample: ``smooth`` (the ``path`` model over the whole run) or ``independent``.
"""

import numpy as np

from magfg.sim.epm_paths import random_epm_paths

MODELS = ("path", "independent")
PATHS = {"smooth": "path", "independent": "independent"}  # --paths name -> model


def independent_configurations(rig, n_epms, n, rng):
    """n independent EPM configurations: positions (n, m, 3) m and axes (n, m, 3), world."""
    centres, in_plane = rig.plane_frames(n_epms)
    half = rig.epm.plane_half_side
    uv = rng.uniform(-half, half, size=(n, n_epms, 2))
    axes = rng.normal(size=(n, n_epms, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    return centres + np.einsum("nmk,mkj->nmj", uv, in_plane), axes


def configurations(rig, model, n_epms, n, rng):
    """n EPM configurations from ``model`` ('path' or 'independent'), see the module docstring."""
    if model == "path":
        return random_epm_paths(rig, n_epms, n, rig.rate, rng)
    if model == "independent":
        return independent_configurations(rig, n_epms, n, rng)
    raise ValueError(f"unknown configuration model {model!r}; choose one of {MODELS}")


def check_paths(paths):
    """``paths`` if it is a ``PATHS`` name, else a ValueError naming the choices."""
    if paths not in PATHS:
        raise ValueError(f"unknown EPM paths {paths!r}; choose one of {', '.join(PATHS)}")
    return paths


def run_configurations(rig, paths, n_epms, n, rng):
    """The n EPM configurations of a simulated run, one per sample, from ``paths`` (a ``PATHS`` name)."""
    return configurations(rig, PATHS[check_paths(paths)], n_epms, n, rng)
