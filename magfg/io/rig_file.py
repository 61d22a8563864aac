"""Rig files with a [calibration] section: the input rig file's text, its calibration replaced.

The section holds a ``magfg.core.rig_calibration.RigCalibration`` (read back by
``magfg.core.rig.load_rig`` as ``Rig.calibration``) and the calibration's residual relative
field error; floats are written with ``repr``, so they read back exactly.
"""

import re
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from factors.lie import so3_log

_HEADER = re.compile(r"^\s*\[\[?\s*([A-Za-z0-9_.\"' -]+?)\s*\]\]?\s*(#.*)?$")


def _number(x):
    return repr(float(x))


def _vector(values):
    return "[" + ", ".join(_number(x) for x in np.ravel(values)) + "]"


def calibration_section(calibration, field_relative_error, axis_rotation_vectors=None, sessions=(), date=None):
    """The [calibration] TOML text of ``calibration``; per EPM the axis rotation as a rotation
    vector (rad), ``axis_rotation_vectors`` (m, 3) if given (so that the file reproduces the
    matrices exactly as ``so3_exp`` of them), else ``so3_log`` of the matrices."""
    rotvecs = so3_log(calibration.epm_axis_rotation) if axis_rotation_vectors is None else axis_rotation_vectors
    date = date or datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = ["[calibration]",
             "# Written by magfg calibrate --rig-session on " + date + (", from:" if sessions else "."),
             *[f"#   {s}" for s in sessions],
             "# true = corrected(reported): see magfg.core.rig_calibration and data/README.md.",
             f"field_relative_error = {_number(field_relative_error)}  # rms relative field residual beyond noise",
             "hall_matrix = [" + ", ".join(_vector(row) for row in calibration.hall_matrix) + "]  # raw = H B + offset",
             f"hall_offset = {_vector(calibration.hall_offset)}  # T, sensor frame",
             f"accel_bias = {_vector(calibration.accel_bias)}  # m/s², sensor frame"]
    for j in range(calibration.n_epms):
        lines += ["", "[[calibration.epm]]  # EPM " + str(j + 1),
                  f"position_offset = {_vector(calibration.epm_position[j])}  # m, world: true − reported centre",
                  f"axis_rotation = {_vector(rotvecs[j])}  # rad, rotation vector: true axis = Exp(this) · reported",
                  f"moment_scale = {_number(calibration.moment_scale[j])}  # true / reported moment"]
    return "\n".join(lines) + "\n"


def _is_calibration(name):
    return name == "calibration" or name.startswith("calibration.")


def without_calibration(text):
    """``text`` (a rig file) without its [calibration] tables; the comments that lead into the
    next other table stay."""
    kept, inside, pending = [], False, []
    for line in text.splitlines(keepends=True):
        header = _HEADER.match(line)
        if header:
            name = header.group(1).replace(" ", "")
            if _is_calibration(name):
                inside, pending = True, []
                continue
            if inside:
                kept += pending
            inside, pending = False, []
        if inside:
            pending = pending + [line] if line.strip() == "" or line.lstrip().startswith("#") else []
            continue
        kept.append(line)
    return "".join(kept)


def with_calibration(text, section):
    """A rig file's text with its [calibration] replaced by ``section`` (at the end)."""
    base = without_calibration(text).rstrip("\n")
    return base + "\n\n" + section


def write_calibrated_rig(path, rig_text, calibration, field_relative_error, axis_rotation_vectors=None, sessions=()):
    """Write a complete rig file: ``rig_text`` with the [calibration] of ``calibration``."""
    section = calibration_section(calibration, field_relative_error, axis_rotation_vectors, sessions)
    Path(path).write_text(with_calibration(rig_text, section))
