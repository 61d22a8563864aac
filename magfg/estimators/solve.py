"""Levenberg–Marquardt driven from Python, for graphs of many CustomFactors.

GTSAM 4.3's own optimizers (and ``Marginals`` built from a nonlinear graph) hand each
Python ``CustomFactor`` callback a copy of the whole ``Values``, so one iteration over a
recording of N blocks costs O(N²) (1,500 blocks: seconds instead of a fraction of one).
Linearizing from Python passes the caller's ``Values`` by reference, so this loop —
linearize, damp, solve with GTSAM's sparse elimination, retract — stays O(N).
"""

from dataclasses import dataclass

import gtsam
import numpy as np


@dataclass
class SolveResult:
    values: gtsam.Values
    linearized: gtsam.GaussianFactorGraph  # at the solution, for marginal covariances
    error: float  # 0.5 Σ whitened residual² at the solution
    iterations: int


_I6, _ZERO6, _UNIT6 = np.eye(6), np.zeros(6), gtsam.noiseModel.Unit.Create(6)


def levenberg_marquardt(graph, values, max_iterations=100, relative_tolerance=1e-6, initial_lambda=1e-5):
    """Minimize ``graph`` from ``values`` (every variable a Pose3) with LM damping λ·I.

    Each candidate step is linearized once; its error is read from that linearization, so
    an accepted step costs one pass over the factors. (For robust noise models this is
    the reweighted error, which is what the step acceptance needs.)
    """
    keys = list(values.keys())
    zero = gtsam.VectorValues()
    for key in keys:
        zero.insert(key, _ZERO6)
    linearized = graph.linearize(values)
    error = linearized.error(zero)  # 0.5 Σ whitened residual² at the point itself
    lam = initial_lambda
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        while True:
            damped = linearized.clone()
            for key in keys:
                damped.add(key, np.sqrt(lam) * _I6, _ZERO6, _UNIT6)
            candidate = values.retract(damped.optimize())
            candidate_linearized = graph.linearize(candidate)
            candidate_error = candidate_linearized.error(zero)
            if candidate_error <= error:
                break
            lam *= 10.0
            if lam > 1e10:
                return SolveResult(values, linearized, error, iterations)
        decrease = error - candidate_error
        values, error, linearized = candidate, candidate_error, candidate_linearized
        lam = max(lam / 10.0, 1e-12)
        if decrease <= relative_tolerance * max(error, 1e-300):
            break
    return SolveResult(values, linearized, error, iterations)
