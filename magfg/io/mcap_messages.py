"""A run's samples and estimates as Foxglove channels (official Foxglove schemas, ``foxglove-sdk``).

``FoxgloveChannels`` creates the channels on a ``foxglove.Context`` — an MCAP file's
(``magfg.io.mcap_export``) or a live WebSocket server's (``magfg.live.foxglove_server``) —
and logs each sample and estimate at its time t (log time t in ns). Frames: ``world``; the
sensor's frame is ``sensor`` (field and specific force), the estimate's ``sensor_estimate``
and the truth's ``sensor_truth`` (``/tf``). Channels:

- ``/epm/poses`` PosesInFrame: EPM centres (m), z axis along the magnetisation, world.
- ``/sensor/field`` Vector3: field in T, sensor frame; ``/sensor/accel`` Vector3: specific force, m/s².
- ``/sensor/truth`` PoseInFrame: the true pose, world from sensor (recordings with truth).
- ``/sensor/estimate`` PoseInFrame: each ``ok`` estimate, world from sensor.
- ``/sensor/estimate/sigma`` Vector3: the estimate's 1σ position along world x, y, z (m).
- ``/sensor/estimate/quality`` Log: every estimate's quality and reason (Info when ok, else Warning).
- ``/tf`` FrameTransform: world → sensor_estimate (ok estimates) and world → sensor_truth.
- ``/scene`` SceneUpdate: the workspace cube, the EPM cylinders and the estimate's 3σ position
  ellipsoid (green when ok, red otherwise), for the 3D panel.
"""

import itertools

import numpy as np
from foxglove import channels as ch
from foxglove import messages as fm
from scipy.spatial.transform import Rotation

from magfg.io.rosbag_export import axis_orientations

TOPICS = ("/epm/poses", "/sensor/field", "/sensor/accel", "/sensor/truth", "/sensor/estimate",
          "/sensor/estimate/sigma", "/sensor/estimate/quality", "/tf", "/scene")
WORLD, SENSOR, ESTIMATE_FRAME, TRUTH_FRAME = "world", "sensor", "sensor_estimate", "sensor_truth"


def nanoseconds(t):
    """Time t (s, non-negative) as integer ns."""
    if t < 0:
        raise ValueError(f"time {t:g} s is negative; Foxglove log times start at 0")
    return int(round(t * 1e9))


class FoxgloveChannels:
    """The channels of ``TOPICS`` on ``context``; ``rig`` gives the workspace and the EPM size."""

    def __init__(self, context, rig, with_truth):
        self.rig = rig
        c = {"context": context}
        self.epms = ch.PosesInFrameChannel("/epm/poses", **c)
        self.field = ch.Vector3Channel("/sensor/field", **c)
        self.accel = ch.Vector3Channel("/sensor/accel", **c)
        self.truth = ch.PoseInFrameChannel("/sensor/truth", **c) if with_truth else None
        self.estimate = ch.PoseInFrameChannel("/sensor/estimate", **c)
        self.sigma = ch.Vector3Channel("/sensor/estimate/sigma", **c)
        self.quality = ch.LogChannel("/sensor/estimate/quality", **c)
        self.tf = ch.FrameTransformChannel("/tf", **c)
        self.scene = ch.SceneUpdateChannel("/scene", **c)
        self._workspace_logged = False

    @property
    def channels(self):
        return [c for c in (self.epms, self.field, self.accel, self.truth, self.estimate, self.sigma, self.quality,
                            self.tf, self.scene) if c is not None]

    def log_sample(self, t, field, accel, epm_position, epm_axis, truth=None):
        """One sample at t (s): field (3,) T and accel (3,) m/s² (sensor frame), EPM centres (m, 3) m and axes
        (m, 3) (world), truth (rotation (3, 3), position (3,)) world from sensor or None."""
        ns = nanoseconds(t)
        stamp = fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)
        if not self._workspace_logged:
            self.scene.log(fm.SceneUpdate(entities=[self._workspace(stamp)]), log_time=ns)
            self._workspace_logged = True
        quaternions = axis_orientations(epm_axis)
        poses = [_pose(p, q) for p, q in zip(epm_position, quaternions)]
        self.epms.log(fm.PosesInFrame(timestamp=stamp, frame_id=WORLD, poses=poses), log_time=ns)
        self.field.log(_vector(field), log_time=ns)
        self.accel.log(_vector(accel), log_time=ns)
        size = _vector([self.rig.epm.diameter, self.rig.epm.diameter, self.rig.epm.length])
        cylinders = [fm.CylinderPrimitive(pose=pose, size=size, bottom_scale=1.0, top_scale=1.0,
                                          color=fm.Color(r=0.5, g=0.5, b=0.5, a=0.8)) for pose in poses]
        self.scene.log(fm.SceneUpdate(entities=[fm.SceneEntity(timestamp=stamp, frame_id=WORLD, id="epms",
                                                               cylinders=cylinders)]), log_time=ns)
        if truth is not None and self.truth is not None:
            rotation, position = truth
            q = Rotation.from_matrix(rotation).as_quat()
            self.truth.log(fm.PoseInFrame(timestamp=stamp, frame_id=WORLD, pose=_pose(position, q)), log_time=ns)
            self.tf.log(_transform(stamp, TRUTH_FRAME, position, q), log_time=ns)

    def log_estimate(self, estimate):
        """One ``magfg.core.estimate.Estimate`` at its time."""
        ns = nanoseconds(estimate.t)
        stamp = fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)
        text = estimate.quality + (f": {estimate.reason}" if estimate.reason else "")
        level = fm.LogLevel.Info if estimate.ok else fm.LogLevel.Warning
        self.quality.log(fm.Log(timestamp=stamp, level=level, message=text, name="magfg"), log_time=ns)
        q = Rotation.from_matrix(estimate.rotation).as_quat()
        if estimate.ok:
            self.estimate.log(fm.PoseInFrame(timestamp=stamp, frame_id=WORLD, pose=_pose(estimate.position, q)),
                              log_time=ns)
            self.tf.log(_transform(stamp, ESTIMATE_FRAME, estimate.position, q), log_time=ns)
        if estimate.covariance is None or not np.all(np.isfinite(estimate.covariance)):
            return
        covariance = estimate.rotation @ np.asarray(estimate.covariance)[3:, 3:] @ estimate.rotation.T  # world
        self.sigma.log(_vector(np.sqrt(np.diag(covariance))), log_time=ns)
        variances, axes = np.linalg.eigh(covariance)
        axes[:, 2] *= np.sign(np.linalg.det(axes))  # a rotation
        colour = fm.Color(r=0.1, g=0.8, b=0.2, a=0.4) if estimate.ok else fm.Color(r=0.9, g=0.1, b=0.1, a=0.4)
        ellipsoid = fm.SpherePrimitive(pose=_pose(estimate.position, Rotation.from_matrix(axes).as_quat()),
                                       size=_vector(6.0 * np.sqrt(np.maximum(variances, 0.0))), color=colour)
        self.scene.log(fm.SceneUpdate(entities=[fm.SceneEntity(timestamp=stamp, frame_id=WORLD, id="estimate",
                                                               spheres=[ellipsoid])]), log_time=ns)

    def _workspace(self, stamp):
        half = self.rig.workspace_side / 2.0
        corners = np.array(list(itertools.product((-half, half), repeat=3)))
        points = [fm.Point3(x=float(c[0]), y=float(c[1]), z=float(c[2]))
                  for a, b in itertools.combinations(range(8), 2)
                  if np.count_nonzero(corners[a] != corners[b]) == 1 for c in (corners[a], corners[b])]
        line = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.002, points=points,
                                color=fm.Color(r=0.7, g=0.7, b=0.7, a=1.0))
        return fm.SceneEntity(timestamp=stamp, frame_id=WORLD, id="workspace", lines=[line])

    def close(self):
        for channel in self.channels:
            channel.close()


def _vector(v):
    return fm.Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _pose(position, quaternion_xyzw):
    x, y, z, w = (float(c) for c in quaternion_xyzw)
    return fm.Pose(position=_vector(position), orientation=fm.Quaternion(x=x, y=y, z=z, w=w))


def _transform(stamp, child, position, quaternion_xyzw):
    x, y, z, w = (float(c) for c in quaternion_xyzw)
    return fm.FrameTransform(timestamp=stamp, parent_frame_id=WORLD, child_frame_id=child,
                             translation=_vector(position), rotation=fm.Quaternion(x=x, y=y, z=z, w=w))
