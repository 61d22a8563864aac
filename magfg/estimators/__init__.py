"""Pose estimators: the paper's EKF, the global initializer, the fixed-lag smoother and the batch solve.

Builds on ``factors`` (measurement models) and ``magfg.core``; knows nothing of files,
the simulator, the drivers or the command line.
"""
