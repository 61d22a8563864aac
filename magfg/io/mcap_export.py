"""A recording and its estimates as an MCAP file for Foxglove (channels of ``magfg.io.mcap_messages``)."""

from pathlib import Path

from scipy.spatial.transform import Rotation

from magfg.io.mcap_messages import FoxgloveChannels


def write_mcap(path, recording, estimates, rig):
    """Write ``recording``'s samples and ``estimates`` (``Estimate`` list) in time order to the MCAP file ``path``."""
    import foxglove

    context = foxglove.Context()
    writer = foxglove.open_mcap(Path(path), allow_overwrite=True, context=context)
    try:
        channels = FoxgloveChannels(context, rig, recording.has_truth)
        truth_rotation = (Rotation.from_quat(recording.truth_orientation, scalar_first=True).as_matrix()
                          if recording.has_truth else None)
        order = sorted(estimates, key=lambda e: e.t)
        k = 0
        for i in range(recording.n_samples):
            t = float(recording.t[i])
            truth = None if truth_rotation is None else (truth_rotation[i], recording.truth_position[i])
            channels.log_sample(t, recording.mag[i], recording.accel[i], recording.epm_position[i],
                                recording.epm_axis[i], truth)
            while k < len(order) and order[k].t <= t:
                channels.log_estimate(order[k])
                k += 1
        for estimate in order[k:]:
            channels.log_estimate(estimate)
    finally:
        writer.close()
