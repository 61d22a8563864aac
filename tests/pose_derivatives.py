"""Central differences of a one-key GTSAM factor along Pose3.retract, for Jacobian tests."""

import gtsam
import numpy as np


def numerical_jacobian(factor, pose, step=1e-6):
    """(rows, 6) central differences of the factor's unwhitened error along ``pose.retract``."""
    key = factor.keys()[0]
    columns = []
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = step
        errors = []
        for sign in (1, -1):
            values = gtsam.Values()
            values.insert(key, pose.retract(sign * xi))
            errors.append(factor.unwhitenedError(values))
        columns.append((errors[0] - errors[1]) / (2 * step))
    return np.stack(columns, axis=-1)
