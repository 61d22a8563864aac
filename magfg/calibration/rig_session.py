"""Rig calibration from a session: one batch MAP solve (GTSAM) of a ``RigCalibration``.

Unknowns (conventions of ``magfg.core.rig_calibration``): per EPM j its centre offset d_j
(m, world), axis rotation A_j (a Rot3, true axis = A_j · reported axis) and moment scale
s_j; the Hall matrix H (9, row-major) and offset o (T, sensor frame); the accelerometer bias
b (m/s², sensor frame). Each screened sample gives

    raw Hall reading  = H Rᵀ Σ_j B_j(p; c_j + d_j, A_j a_j, s_j m_j) + o + noise
    raw accelerometer = Rᵀ (−g) + b + noise

with the sensor pose (R, p) the tracker's (the recording's ``truth/``) or, without truth,
one unknown Pose3 per static pose of a ``poses`` tour (self-calibration). Priors are the rig
file's error budget (zero mean, its σ); noise is ``graph_noise(rig)``; the field model is
``rig.field_model``. Each block of samples is one CustomFactor whose callback evaluates all
its samples at once (numpy) and returns whitened residuals and analytic Jacobians:
∂B_j/∂d_j = −G_j; ∂B_j/∂s_j = B_j/s_j; for a right perturbation δ of A_j the magnet turns
about its centre by ω = A_j δ, and a body turned by ω has the field
B(p) + ω × B − G (ω × r) (r = p − centre), so ∂B_j/∂δ = (−[B_j]× + G_j [r_j]×) A_j — exact
for any field model whose gradient is exact (the cylinder is axially symmetric, so turning
it is turning its axis); H, o and b enter linearly.

The Hall matrix's prior treats its 9 entries as independent: σ = hall_gain on the diagonal,
hall_misalignment off it. Self-calibration takes the static poses from a ``--poses K`` tour of
equal dwells (sample i of N at pose ⌊i·K/N⌋, as ``magfg simulate --motion poses`` records
them); each pose starts from the global initializer and is one unknown Pose3 (no prior).

A parameter is *determined* when its posterior σ is at most ``DETERMINED_RATIO`` × its prior
σ (the data carry at least 3× the prior's information about it); otherwise it stays, in
effect, at its prior and the report names it. The eigenvalues of the posterior covariance in
prior-σ units count the determined directions; a session that leaves more directions open
than the gauges no session can fix (``TRACKED_GAUGES``, ``SELF_CALIBRATION_GAUGES``) is
refused, saying how many poses would do.
"""

import math
from dataclasses import dataclass, field

import gtsam
import numpy as np

from factors.lie import hat, so3_exp, so3_log
from magfg.core.rig_calibration import RigCalibration
from magfg.core.sample import SampleAccount
from magfg.estimators.blocks import Block, blocks_of
from magfg.estimators.initializer import GlobalInitializer, InitializerSettings
from magfg.estimators.noise import graph_noise

DETERMINED_RATIO = 0.5  # posterior σ / prior σ at or below which a parameter (direction) is determined
# Directions no session determines (they stay at their prior): a common scale of the Hall gain
# and every moment (H c, s / c give the same readings); without truth also a common shift of
# every EPM centre (the poses shift with it).
TRACKED_GAUGES = 1
SELF_CALIBRATION_GAUGES = 4
# Measured (rig seeds 1–3, 8 s tours): 3 poses determine all but the gauges; 1–2 leave the accel
# bias or the Hall misalignment open.
SELF_CALIBRATION_POSES = 3
MAX_REDUCED_CHI2 = 1000.0  # residuals of ~30 σ are no rig error but a wrong pose or model (as the batch's misfit)
CHUNK = 500  # samples per factor of a tracked session
MIN_SAMPLES_PER_POSE = 10  # usable field samples a self-calibration pose needs
START_SETTINGS = InitializerSettings(candidates=1024, max_position_sigma=0.02, max_rotation_sigma=math.radians(10.0))
INIT_SAMPLES = 20  # of them, evenly spread, give the pose its start (the global initializer; its cost grows with them)


class CalibrationRefused(ValueError):
    """The session cannot calibrate the rig; the message says why and what would."""


@dataclass
class Segment:
    """Screened samples sharing one factor: raw mag (k, 3) T with EPM states (k, m, 3); raw
    accel (a, 3) m/s²; the sensor poses R (k, 3, 3) / (a, 3, 3), p (k, 3) of a tracked session,
    or None when the segment is one unknown static pose."""

    mag: np.ndarray
    epm_position: np.ndarray
    epm_axis: np.ndarray
    accel: np.ndarray
    gravity: np.ndarray  # (3,) m/s², world
    mag_rotation: np.ndarray | None = None
    mag_position: np.ndarray | None = None
    accel_rotation: np.ndarray | None = None


@dataclass
class ParameterReport:
    name: str
    unit: str
    value: float  # in ``unit``
    sigma: float  # posterior, in ``unit``
    prior_sigma: float  # in ``unit``

    @property
    def determined(self):
        return self.sigma <= DETERMINED_RATIO * self.prior_sigma


@dataclass
class RigSessionResult:
    calibration: RigCalibration
    axis_rotation_vectors: np.ndarray  # (m, 3) rad: calibration.epm_axis_rotation = so3_exp(these)
    parameters: list  # ParameterReport, in the order of ``parameter_vector``
    covariance: np.ndarray  # (n, n) posterior of the parameter vector (SI units, rotations in rad)
    determined_directions: int
    directions: int
    poses: int
    field_relative_error: float  # rms relative field residual beyond sensor noise
    reduced_chi2: float  # of the whole solve (priors included), per degree of freedom
    samples_used: int
    accounts: list = field(default_factory=list)  # SampleAccount per recording
    iterations: int = 0

    @property
    def undetermined(self):
        return [p.name for p in self.parameters if not p.determined]


def parameter_vector(calibration, axis_rotation_vectors):
    """The calibration as the solve's parameter vector (SI, rotation vectors in rad), the order of
    ``_parameter_layout``: per EPM offset (3), axis rotation (3), moment scale (1); H (9), o (3), b (3)."""
    parts = []
    for j in range(calibration.n_epms):
        parts += [calibration.epm_position[j], axis_rotation_vectors[j], [calibration.moment_scale[j]]]
    parts += [calibration.hall_matrix.ravel(), calibration.hall_offset, calibration.accel_bias]
    return np.concatenate(parts)


def _parameter_layout(m, budget):
    """[(name, unit, scale to unit, prior σ in SI)] for every coordinate of ``parameter_vector``."""
    layout = []
    for j in range(1, m + 1):
        layout += [(f"EPM {j} offset {a}", "mm", 1e3, budget.epm_position) for a in "xyz"]
        layout += [(f"EPM {j} axis rotation {a}", "°", math.degrees(1.0), budget.epm_axis) for a in "xyz"]
        layout += [(f"EPM {j} moment scale − 1", "%", 100.0, budget.moment_spread)]
    for i in range(3):
        for k in range(3):
            sigma = budget.hall_gain if i == k else budget.hall_misalignment
            layout.append((f"Hall matrix ({i + 1},{k + 1}) − I", "%", 100.0, sigma))
    layout += [(f"Hall offset {a}", "µT", 1e6, budget.hall_offset) for a in "xyz"]
    layout += [(f"accel bias {a}", "mg", 1e3 / 9.80665, budget.accel_bias) for a in "xyz"]
    return layout


def _keys(m):
    return {
        "offset": [gtsam.symbol("d", j) for j in range(m)],
        "axis": [gtsam.symbol("a", j) for j in range(m)],
        "scale": [gtsam.symbol("s", j) for j in range(m)],
        "hall": gtsam.symbol("h", 0),
        "offset_T": gtsam.symbol("o", 0),
        "bias": gtsam.symbol("b", 0),
    }


def _state(values, keys, m):
    """(offsets (m, 3), axis rotations (m, 3, 3), scales (m,), H (3, 3), o (3,), b (3,)) from values."""
    return (np.array([values.atVector(k) for k in keys["offset"]]),
            np.array([values.atRot3(k).matrix() for k in keys["axis"]]),
            np.array([values.atVector(k)[0] for k in keys["scale"]]),
            values.atVector(keys["hall"]).reshape(3, 3),
            values.atVector(keys["offset_T"]), values.atVector(keys["bias"]))


def epm_fields(field_model, position, epm_position, epm_axis, epm_moment, calibration_state):
    """Each EPM's true field B_j (k, m, 3) T and gradient G_j (k, m, 3, 3) T/m at ``position`` (k, 3),
    world frame, with the true centres r_j offsets (k, m, 3): the reported EPM states corrected by
    ``calibration_state`` (offsets, axis rotations, scales)."""
    offsets, rotations, scales = calibration_state
    centres = epm_position + offsets
    axes = np.einsum("mij,kmj->kmi", rotations, epm_axis)
    moments = epm_moment * scales
    m = epm_position.shape[1]
    fields, gradients = zip(*(field_model(position, centres[:, j:j + 1], axes[:, j:j + 1], moments[j:j + 1])
                              for j in range(m)))
    return np.stack(fields, axis=1), np.stack(gradients, axis=1), position[:, None, :] - centres


class _Model:
    """The measurement model of one session: field model, moments, noise."""

    def __init__(self, rig, epm_moment):
        self.field_model = rig.field_model
        self.epm_moment = np.asarray(epm_moment, dtype=float)
        self.noise = graph_noise(rig)
        self.m = len(self.epm_moment)

    def field_residuals(self, segment, state, pose=None, jacobians=False):
        """Whitened field residuals (3k,) of ``segment`` and, if asked, their Jacobians
        {name: (3k, dim)} (names as ``_keys``, per EPM lists; 'pose' when the pose is unknown)."""
        offsets, rotations, scales, H, o, _ = state
        if pose is None:
            R, p = segment.mag_rotation, segment.mag_position
        else:
            k = len(segment.mag)
            R, p = np.broadcast_to(pose.rotation().matrix(), (k, 3, 3)), np.broadcast_to(pose.translation(), (k, 3))
        B, G, r = epm_fields(self.field_model, p, segment.epm_position, segment.epm_axis, self.epm_moment,
                             (offsets, rotations, scales))
        b = np.einsum("kji,kj->ki", R, B.sum(axis=1))  # field, sensor frame
        sigma = self.noise.field_sigmas(segment.mag)
        residual = ((b @ H.T + o - segment.mag) / sigma).ravel()
        if not jacobians:
            return residual, None
        HRt = np.einsum("ij,klj->kil", H, R)  # H Rᵀ per sample (k, 3, 3): Σ_j H_ij R_lj
        w = 1.0 / sigma[..., None]
        J = {"offset": [], "axis": [], "scale": []}
        for j in range(self.m):
            J["offset"].append(w * (HRt @ -G[:, j]))
            tilt = (-hat(B[:, j]) + G[:, j] @ hat(r[:, j])) @ rotations[j]
            J["axis"].append(w * (HRt @ tilt))
            J["scale"].append(w * (HRt @ (B[:, j] / scales[j])[..., None]))
        hall = np.zeros((len(b), 3, 9))
        for i in range(3):
            hall[:, i, 3 * i:3 * i + 3] = b
        J["hall"] = w * hall
        J["offset_T"] = w * np.broadcast_to(np.eye(3), (len(b), 3, 3))
        if pose is not None:
            gradient_sensor = np.einsum("kji,kjl,klm->kim", R, G.sum(axis=1), R)  # Rᵀ G R
            J["pose"] = w * np.concatenate([H @ hat(b), H @ gradient_sensor], axis=-1)
        return residual, {name: ([x.reshape(-1, x.shape[-1]) for x in v] if isinstance(v, list)
                                 else v.reshape(-1, v.shape[-1])) for name, v in J.items()}

    def accel_residuals(self, segment, bias, pose=None):
        """Whitened accelerometer residuals (3a,), their Jacobians w.r.t. b (3a, 3) and the pose (3a, 6)."""
        sigma = self.noise.gravity * np.linalg.norm(segment.gravity)
        if pose is None:
            R = segment.accel_rotation
        else:
            R = np.broadcast_to(pose.rotation().matrix(), (len(segment.accel), 3, 3))
        f = np.einsum("kji,j->ki", R, -segment.gravity)
        residual = ((f + bias - segment.accel) / sigma).ravel()
        a = len(segment.accel)
        J_bias = np.tile(np.eye(3) / sigma, (a, 1))
        J_pose = np.concatenate([hat(f), np.zeros((a, 3, 3))], axis=-1).reshape(-1, 6) / sigma
        return residual, J_bias, J_pose


def _segment_factors(model, segment, keys, pose_key):
    """CustomFactors (field, accel) of one segment, each one vectorized callback."""
    m = model.m
    param_keys = keys["offset"] + keys["axis"] + keys["scale"] + [keys["hall"], keys["offset_T"]]
    field_keys = param_keys + ([pose_key] if pose_key is not None else [])
    factors = []

    def field_error(this, values, jacobians):
        state = _state(values, keys, m)
        pose = values.atPose3(pose_key) if pose_key is not None else None
        residual, J = model.field_residuals(segment, state, pose, jacobians is not None)
        if jacobians is not None:
            blocks = J["offset"] + J["axis"] + J["scale"] + [J["hall"], J["offset_T"]]
            if pose_key is not None:
                blocks.append(J["pose"])
            for i, block in enumerate(blocks):
                jacobians[i] = block
        return residual

    if len(segment.mag):
        factors.append(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3 * len(segment.mag)),
                                          field_keys, field_error))
    if len(segment.accel):
        accel_keys = [keys["bias"]] + ([pose_key] if pose_key is not None else [])

        def accel_error(this, values, jacobians):
            pose = values.atPose3(pose_key) if pose_key is not None else None
            residual, J_bias, J_pose = model.accel_residuals(segment, values.atVector(keys["bias"]), pose)
            if jacobians is not None:
                jacobians[0] = J_bias
                if pose_key is not None:
                    jacobians[1] = J_pose
            return residual

        factors.append(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(3 * len(segment.accel)),
                                          accel_keys, accel_error))
    return factors


def _check_budget(budget):
    sigmas = {k: getattr(budget, k) for k in ("epm_position", "epm_axis", "moment_spread", "hall_gain",
                                              "hall_offset", "hall_misalignment", "accel_bias")}
    zero = [k for k, v in sigmas.items() if not v > 0]
    if zero:
        raise ValueError(f"error budget {budget.name!r} gives no prior σ for {', '.join(zero)}: a calibration "
                         "needs a budget whose every σ is positive (e.g. 'realistic')")


def _priors(keys, m, budget):
    graph = gtsam.NonlinearFactorGraph()
    for j in range(m):
        graph.add(gtsam.PriorFactorVector(keys["offset"][j], np.zeros(3),
                                          gtsam.noiseModel.Isotropic.Sigma(3, budget.epm_position)))
        graph.add(gtsam.PriorFactorRot3(keys["axis"][j], gtsam.Rot3(),
                                        gtsam.noiseModel.Isotropic.Sigma(3, budget.epm_axis)))
        graph.add(gtsam.PriorFactorVector(keys["scale"][j], np.ones(1),
                                          gtsam.noiseModel.Isotropic.Sigma(1, budget.moment_spread)))
    hall_sigmas = np.where(np.eye(3, dtype=bool), budget.hall_gain, budget.hall_misalignment).ravel()
    graph.add(gtsam.PriorFactorVector(keys["hall"], np.eye(3).ravel(), gtsam.noiseModel.Diagonal.Sigmas(hall_sigmas)))
    graph.add(gtsam.PriorFactorVector(keys["offset_T"], np.zeros(3),
                                      gtsam.noiseModel.Isotropic.Sigma(3, budget.hall_offset)))
    graph.add(gtsam.PriorFactorVector(keys["bias"], np.zeros(3),
                                      gtsam.noiseModel.Isotropic.Sigma(3, budget.accel_bias)))
    return graph


def _initial(keys, m):
    values = gtsam.Values()
    for j in range(m):
        values.insert(keys["offset"][j], np.zeros(3))
        values.insert(keys["axis"][j], gtsam.Rot3())
        values.insert(keys["scale"][j], np.ones(1))
    values.insert(keys["hall"], np.eye(3).ravel())
    values.insert(keys["offset_T"], np.zeros(3))
    values.insert(keys["bias"], np.zeros(3))
    return values


def _screened(recording, rig, account):
    """Per-sample usability of a recording's field (N,) and accelerometer (N,) readings, by the
    estimators' ``SampleScreen`` on the raw readings (blocks of one sample)."""
    blocks = blocks_of(recording, 1, account, rig=rig)
    return (np.array([b.n_configurations == 1 for b in blocks], dtype=bool),
            np.array([b.accel_count == 1 for b in blocks], dtype=bool))


def _quaternion_matrices(q):
    """Rotation matrices (N, 3, 3) from quaternions (N, 4) w, x, y, z."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], axis=1)


def tracked_segments(recording, field_ok, accel_ok):
    """Segments of ``CHUNK`` samples with the tracker's poses (the recording's truth)."""
    R = _quaternion_matrices(recording.truth_orientation)
    segments = []
    for start in range(0, recording.n_samples, CHUNK):
        sl = slice(start, start + CHUNK)
        f, a = field_ok[sl], accel_ok[sl]
        segments.append(Segment(recording.mag[sl][f], recording.epm_position[sl][f], recording.epm_axis[sl][f],
                                recording.accel[sl][a], recording.gravity, R[sl][f],
                                recording.truth_position[sl][f], R[sl][a]))
    return segments


def tour_segments(recording, field_ok, accel_ok, poses):
    """One segment per static pose of a ``poses`` tour: equal dwells, sample i at pose ⌊i·K/N⌋
    (as ``magfg simulate --motion poses`` visits them)."""
    n = recording.n_samples
    if poses > n:
        raise ValueError(f"{poses} poses do not fit in the recording's {n} samples")
    dwell = np.arange(n) * poses // n
    return [Segment(recording.mag[(dwell == k) & field_ok], recording.epm_position[(dwell == k) & field_ok],
                    recording.epm_axis[(dwell == k) & field_ok], recording.accel[(dwell == k) & accel_ok],
                    recording.gravity) for k in range(poses)]


def _initial_pose(initializer, segment, samples):
    """A static pose's start: the global initializer on ``samples`` of the segment's screened
    samples, evenly spread over it, as one block (its grid search costs in proportion to them)."""
    pick = np.unique(np.linspace(0, len(segment.mag) - 1, samples).round().astype(int))
    total = segment.accel.sum(axis=0)
    up = total / np.linalg.norm(total) if len(segment.accel) else None
    return initializer.solve([Block(t=0.0, mag=segment.mag[pick], epm_position=segment.epm_position[pick],
                                    epm_axis=segment.epm_axis[pick], up_sensor=up, accel_count=len(segment.accel))])


def calibrate_rig(recordings, rig, budget="realistic", poses=None):
    """Solve the rig calibration from ``recordings`` (all of one rig, same EPM count and moments).

    With ``poses`` None every recording needs truth (tracked session); with ``poses`` K each
    recording is a tour of K static poses of unknown pose (self-calibration). Raises
    ``CalibrationRefused`` when the session cannot determine the rig, ValueError on bad input.
    """
    if not recordings:
        raise ValueError("a rig session needs at least one recording")
    budget = rig.error_budget(budget)
    _check_budget(budget)
    epm_moment = np.asarray(recordings[0].epm_moment, dtype=float)
    for recording in recordings:
        if recording.n_epms != len(epm_moment) or not np.allclose(recording.epm_moment, epm_moment):
            raise ValueError("the session's recordings have different EPMs (count or moments); "
                             "calibrate one rig at a time")
        if poses is None and not recording.has_truth:
            raise ValueError("a recording of the session has no truth/ poses: give the tour's pose count "
                             "(--poses K) to self-calibrate, or record the tracker's poses")
    m = len(epm_moment)
    nominal = rig.with_calibration(None)
    model = _Model(nominal.assuming_errors("none"), epm_moment)  # the rig errors are unknowns here, not noise
    keys = _keys(m)
    graph = _priors(keys, m, budget)
    values = _initial(keys, m)
    accounts, segments, pose_keys, used = [], [], [], 0
    # The poses' starts come from the uncalibrated rig, its field noise allowing for the budget's
    # errors; they need only be in the joint solve's basin.
    initializer = GlobalInitializer(nominal.assuming_errors(budget.name), epm_moment, START_SETTINGS)
    for recording in recordings:
        account = SampleAccount()
        field_ok, accel_ok = _screened(recording, rig, account)
        accounts.append(account)
        if poses is None:
            segments += [(s, None) for s in tracked_segments(recording, field_ok, accel_ok)]
        else:
            for s in tour_segments(recording, field_ok, accel_ok, poses):
                if len(s.mag) < MIN_SAMPLES_PER_POSE:
                    raise CalibrationRefused(f"a pose of the tour has {len(s.mag)} usable field sample(s), fewer "
                                             f"than {MIN_SAMPLES_PER_POSE}; is --poses {poses} the tour's pose count?")
                init = _initial_pose(initializer, s, INIT_SAMPLES)
                if not init.ok:
                    raise CalibrationRefused(f"a pose of the tour cannot be found from its data: {init.reason}")
                key = gtsam.symbol("x", len(pose_keys))
                pose_keys.append(key)
                values.insert(key, gtsam.Pose3(gtsam.Rot3(init.rotation), init.position))
                segments.append((s, key))
        used += account.used
    n_params = 7 * m + 15
    if used < n_params:
        raise CalibrationRefused(f"the session has {used} usable field sample(s), fewer than the {n_params} "
                                 "rig parameters")
    for segment, key in segments:
        for factor in _segment_factors(model, segment, keys, key):
            graph.add(factor)
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-8)
    params.setMaxIterations(50)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    solved = optimizer.optimize()
    return _result(graph, solved, keys, m, budget, model, segments, accounts, optimizer.iterations(),
                   n_poses=len(pose_keys) if poses is not None else None, recordings=recordings)


def _result(graph, solved, keys, m, budget, model, segments, accounts, iterations, n_poses, recordings):
    offsets, rotations, scales, H, o, b = _state(solved, keys, m)
    rotvecs = so3_log(rotations)
    calibration = RigCalibration(offsets, so3_exp(rotvecs), scales, H, o, b)
    ordered = []
    for j in range(m):
        ordered += [keys["offset"][j], keys["axis"][j], keys["scale"][j]]
    ordered += [keys["hall"], keys["offset_T"], keys["bias"]]
    joint = gtsam.Marginals(graph, solved).jointMarginalCovariance(gtsam.KeyVector(ordered))
    covariance = np.block([[joint.at(a, c) for c in ordered] for a in ordered])
    layout = _parameter_layout(m, budget)
    vector = parameter_vector(calibration, rotvecs)
    nominal = parameter_vector(RigCalibration.identity(m), np.zeros((m, 3)))
    sigma = np.sqrt(np.diag(covariance))
    reports = [ParameterReport(name, unit, (value - zero) * scale, s * scale, prior * scale)
               for (name, unit, scale, prior), value, zero, s in zip(layout, vector, nominal, sigma)]
    prior_sigma = np.array([p for *_, p in layout])
    scaled = covariance / np.outer(prior_sigma, prior_sigma)
    eigenvalues = np.linalg.eigvalsh(scaled)
    determined = int(np.sum(eigenvalues <= DETERMINED_RATIO ** 2))
    residual_error = _field_relative_error(model, segments, solved, keys, m)
    poses = n_poses if n_poses is not None else sum(_distinct_poses(r) for r in recordings)
    rows = sum(3 * (len(s.mag) + len(s.accel)) for s, _ in segments)
    reduced_chi2 = 2.0 * graph.error(solved) / max(rows - 6 * (n_poses or 0), 1)
    result = RigSessionResult(calibration, rotvecs, reports, covariance, determined, len(vector), poses,
                              residual_error, reduced_chi2, sum(a.used for a in accounts), accounts, iterations)
    if reduced_chi2 > MAX_REDUCED_CHI2:
        raise CalibrationRefused(
            f"no rig calibration explains the session: χ²/dof = {reduced_chi2:.0f} > {MAX_REDUCED_CHI2:g} "
            f"(residual field error {100 * residual_error:.2f} %); a sensor that moved within a pose, --poses that "
            "is not the tour's pose count, or tracker poses or EPM poses out of step with the readings")
    gauges = TRACKED_GAUGES if n_poses is None else SELF_CALIBRATION_GAUGES
    if len(vector) - determined > gauges:
        raise CalibrationRefused(_refusal(determined, len(vector), gauges, poses, result.samples_used, n_poses is not None))
    return result


def _refusal(determined, directions, gauges, poses, samples, self_calibration):
    """Why a session is refused, and how many poses would do (at the rate its own poses determined directions)."""
    wanted = directions - gauges
    per_pose = determined / max(poses, 1)
    if self_calibration:
        needed = f"self-calibration needs at least {SELF_CALIBRATION_POSES} static poses of distinct orientation"
    elif per_pose == 0:
        needed = "no number of such poses would: the EPMs must move during the session"
    else:
        needed = (f"at least {math.ceil(wanted / per_pose)} poses like these would be needed (fewer with the EPMs "
                  "moving during each pose)")
    return (f"the session determines {determined} of the {directions} rig parameter directions (posterior σ at most "
            f"{DETERMINED_RATIO:g} × the prior's) from {poses} pose(s) and {samples} usable samples; a calibration "
            f"must determine all but the {gauges} that no session can: {needed}")


def _distinct_poses(recording):
    """How many distinct tracked poses a recording holds (runs of an unchanged truth pose)."""
    pose = np.hstack([recording.truth_position, recording.truth_orientation])
    return 1 + int(np.count_nonzero(np.any(np.abs(np.diff(pose, axis=0)) > 1e-9, axis=1)))


def _field_relative_error(model, segments, values, keys, m):
    """rms relative field residual beyond sensor noise: √max(0, mean((r/|B|)²) − mean((σ_noise/|B|)²))."""
    state = _state(values, keys, m)
    ratio, floor = [], []
    for segment, key in segments:
        if not len(segment.mag):
            continue
        pose = values.atPose3(key) if key is not None else None
        residual, _ = model.field_residuals(segment, state, pose)
        sigma = model.noise.field_sigmas(segment.mag)
        magnitude = np.linalg.norm(segment.mag, axis=1, keepdims=True)
        ratio.append((residual.reshape(-1, 3) * sigma / magnitude).ravel())
        floor.append(np.broadcast_to(model.noise.field / magnitude, sigma.shape).ravel())
    ratio, floor = np.concatenate(ratio), np.concatenate(floor)
    return float(np.sqrt(max(0.0, np.mean(ratio ** 2) - np.mean(floor ** 2))))
