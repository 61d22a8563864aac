"""A rig calibration applied to data: what the estimators see when ``rig.calibration`` is set.

Readings and EPM states are corrected (``RigCalibration.corrected_sample`` for one sample,
``corrected_recording`` for a whole recording, vectorized alike) before any screen or factor
sees them; the saturation flags stay those of the raw readings, as the chips set them.
"""

from dataclasses import replace

import numpy as np


def checked(calibration, n_epms):
    """``calibration``, refused (ValueError) when it was made for another number of EPMs."""
    calibration.check_epms(n_epms)
    return calibration


def corrected_recording(recording, calibration):
    """``recording`` as the calibrated rig sees it: true EPM centres, axes and moments, the field
    (T, sensor frame) and specific force (m/s², sensor frame) from the raw readings."""
    checked(calibration, recording.n_epms)
    position, axis = calibration.true_epm_states(recording.epm_position, recording.epm_axis)
    return replace(recording, epm_position=position, epm_axis=axis,
                   epm_moment=calibration.true_moments(recording.epm_moment),
                   mag=calibration.field_from_reading(recording.mag),
                   accel=calibration.specific_force_from_reading(recording.accel))


def corrected_moments(calibration, epm_moment):
    """True moments (m,) A·m² of reported ones, refused for another number of EPMs."""
    epm_moment = np.asarray(epm_moment, dtype=float)
    return checked(calibration, len(epm_moment)).true_moments(epm_moment)
