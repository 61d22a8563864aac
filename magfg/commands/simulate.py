"""magfg simulate OUT.h5: write a simulated recording with truth."""

import numpy as np

from magfg.commands.arguments import (add_rig_option, finite, non_negative, output_file, positive, positive_int,
                                     refuse_inapplicable, rig_from_args)
from factors.field_model import FIELD_MODELS
from magfg.io.recording import write_recording
from magfg.core.rig import load_rig
from magfg.sim.epm_paths import EPM_PATHS
from magfg.sim.sensor_motion import MOTIONS, MotionSpec
from magfg.sim.sensor_model import RigDrift
from magfg.sim.simulator import SimulationSpec, simulate


# Options that set one MotionSpec field: flag -> (field, SI per unit given, unit, type, what, the motion it applies to).
MOTION_OPTIONS = {
    "--drift-speed": ("linear_velocity", 1e-3, "MM_PER_S", non_negative, "linear speed in mm/s", "drift"),
    "--drift-rate": ("angular_velocity", np.pi / 180.0, "DEG_PER_S", non_negative, "angular speed in deg/s", "drift"),
    "--spike-size": ("spike_size", 1e-3, "MM", non_negative, "excursion in mm", "spike"),
    "--spike-duration": ("spike_duration", 1.0, "S", positive, "duration in s", "spike"),
    "--poses": ("poses", 1, "K", positive_int, "number of static poses visited in turn", "poses"),
    "--speed": ("speed", 1e-3, "MM_PER_S", non_negative, "mean speed along the path in mm/s", "move"),
    "--turn": ("turn", np.pi / 180.0, "DEG_PER_S", non_negative, "turn rate in deg/s", "move"),
}


def configure(parser):
    rig = load_rig()
    parser.add_argument("out", help="output recording (.h5)")
    parser.add_argument("--epms", type=int, default=2, help="number of EPMs, 1..6 (default 2)")
    parser.add_argument("--seconds", type=positive, default=20.0, help="duration in s (default 20)")
    parser.add_argument("--rate", type=positive, default=rig.rate, help=f"sample rate in Hz (default {rig.rate:g})")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--motion", choices=MOTIONS, default="static", help="sensor motion (default static)")
    defaults = MotionSpec()
    for flag, (field, si, unit, kind, text, motion) in MOTION_OPTIONS.items():
        parser.add_argument(flag, dest=field, type=kind, default=None, metavar=unit,
                            help=f"{motion} only: {text} (default {getattr(defaults, field) / si:g})")
    parser.add_argument("--errors", choices=sorted(rig.error_budgets), default="none",
                        help="error budget from rig.toml (default none: noise only)")
    parser.add_argument("--rig-seed", type=int, default=None, metavar="N",
                        help="seed of the rig errors alone, so recordings with the same N share one physical rig "
                             "(default: drawn from --seed)")
    parser.add_argument("--field-model", choices=FIELD_MODELS, default=None,
                        help=f"EPM field of the truth (default: the rig file's, {rig.epm.field_model})")
    parser.add_argument("--epm-paths", choices=EPM_PATHS, default="random",
                        help="EPM arm paths: smooth random (default), or planned in the loop for information from the "
                             "paper's EKF's posterior (docs/planning.md)")
    add_rig_option(parser)
    parser.add_argument("--position", type=finite, nargs=3, metavar=("X", "Y", "Z"),
                        help="sensor position in m, world frame (default random in the workspace)")
    drift = parser.add_argument_group("rig drift during the recording (default none)")
    drift.add_argument("--moment-drift", type=finite, default=None, metavar="PCT",
                       help="every EPM's moment changes linearly by PCT %% from the first sample to the last "
                            "(-2: the magnets warm and lose 2 %%)")
    drift.add_argument("--moment-step", type=finite, default=None, metavar="PCT",
                       help="every EPM's moment steps by PCT %% at --drift-time")
    drift.add_argument("--hall-step", type=finite, nargs=3, default=None, metavar=("UX", "UY", "UZ"),
                       help="the Hall offset steps by this vector in µT, sensor frame, at --drift-time")
    drift.add_argument("--drift-time", type=non_negative, default=None, metavar="S",
                       help="time of the steps in s from the first sample (default: mid-recording)")


def spec_from_args(args):
    """The SimulationSpec the options ask for; a motion option given for another --motion is a ValueError."""
    refuse_inapplicable({flag: (getattr(args, field), (motion,)) for flag, (field, *_, motion) in MOTION_OPTIONS.items()},
                        args.motion, "--motion")
    overrides = {field: getattr(args, field) * si for field, si, *_ in MOTION_OPTIONS.values()
                 if getattr(args, field) is not None}
    return SimulationSpec(
        n_epms=args.epms, seconds=args.seconds, rate=args.rate, seed=args.seed,
        motion=MotionSpec(kind=args.motion, **overrides), errors=args.errors, rig_seed=args.rig_seed,
        field_model=args.field_model,
        position=None if args.position is None else np.array(args.position), drift=drift_from_args(args),
        epm_paths=args.epm_paths,
    )


def drift_from_args(args):
    """The RigDrift the drift options ask for, or None; --drift-time without a step is a ValueError."""
    if args.moment_drift is None and args.moment_step is None and args.hall_step is None:
        if args.drift_time is not None:
            raise ValueError("--drift-time needs --moment-step or --hall-step")
        return None
    for flag, percent in (("--moment-drift", args.moment_drift), ("--moment-step", args.moment_step)):
        if percent is not None and percent <= -100.0:
            raise ValueError(f"{flag} {percent:g}: a moment cannot lose 100 % or more")
    return RigDrift(moment_ramp=(args.moment_drift or 0.0) / 100.0, moment_step=(args.moment_step or 0.0) / 100.0,
                    hall_step=tuple(1e-6 * np.array(args.hall_step or (0.0, 0.0, 0.0))), step_time=args.drift_time)


def run(args):
    output_file(args.out, "out")
    rig = rig_from_args(args)
    spec = spec_from_args(args)
    rig.error_budget(spec.errors)  # a --rig file without the budget fails here, by name
    recording = simulate(spec, rig)
    write_recording(args.out, recording)
    saturated = int(np.count_nonzero(recording.mag_saturated))
    gyro_saturated = int(np.count_nonzero(recording.gyro_saturated))
    print(f"wrote {args.out}: {recording.n_samples} samples at {args.rate:g} Hz, {recording.n_epms} EPMs, "
          f"motion {args.motion}, EPM paths {args.epm_paths}, errors {args.errors}, field model {recording.attrs['field_model']}, {saturated} saturated magnetometer samples"
          + (f", {gyro_saturated} saturated gyroscope samples" if gyro_saturated else ""))
    return 0
