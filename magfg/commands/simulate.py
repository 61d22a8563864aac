"""magfg simulate OUT.h5: write a simulated recording with truth."""

import numpy as np

from magfg.commands.arguments import finite, non_negative, output_file, positive, refuse_inapplicable
from magfg.io.recording import write_recording
from magfg.core.rig import load_rig
from magfg.sim.sensor_motion import MOTIONS, MotionSpec
from magfg.sim.simulator import SimulationSpec, simulate


# Options that set one MotionSpec field: flag -> (field, SI per unit given, unit, type, what, the motion it applies to).
MOTION_OPTIONS = {
    "--drift-speed": ("linear_velocity", 1e-3, "MM_PER_S", non_negative, "linear speed in mm/s", "drift"),
    "--drift-rate": ("angular_velocity", np.pi / 180.0, "DEG_PER_S", non_negative, "angular speed in deg/s", "drift"),
    "--spike-size": ("spike_size", 1e-3, "MM", non_negative, "excursion in mm", "spike"),
    "--spike-duration": ("spike_duration", 1.0, "S", positive, "duration in s", "spike"),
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
    parser.add_argument("--position", type=finite, nargs=3, metavar=("X", "Y", "Z"),
                        help="sensor position in m, world frame (default random in the workspace)")


def spec_from_args(args):
    """The SimulationSpec the options ask for; a motion option given for another --motion is a ValueError."""
    refuse_inapplicable({flag: (getattr(args, field), (motion,)) for flag, (field, *_, motion) in MOTION_OPTIONS.items()},
                        args.motion, "--motion")
    overrides = {field: getattr(args, field) * si for field, si, *_ in MOTION_OPTIONS.values()
                 if getattr(args, field) is not None}
    return SimulationSpec(
        n_epms=args.epms, seconds=args.seconds, rate=args.rate, seed=args.seed,
        motion=MotionSpec(kind=args.motion, **overrides), errors=args.errors,
        position=None if args.position is None else np.array(args.position),
    )


def run(args):
    output_file(args.out, "out")
    recording = simulate(spec_from_args(args))
    write_recording(args.out, recording)
    saturated = int(np.count_nonzero(recording.mag_saturated))
    print(f"wrote {args.out}: {recording.n_samples} samples at {args.rate:g} Hz, {recording.n_epms} EPMs, "
          f"motion {args.motion}, errors {args.errors}, {saturated} saturated magnetometer samples")
    return 0
