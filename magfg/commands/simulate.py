"""magfg simulate OUT.h5: write a simulated recording with truth."""

import numpy as np

from magfg.io.recording import write_recording
from magfg.core.rig import load_rig
from magfg.sim.sensor_motion import MOTIONS, MotionSpec
from magfg.sim.simulator import SimulationSpec, simulate


def configure(parser):
    rig = load_rig()
    parser.add_argument("out", help="output recording (.h5)")
    parser.add_argument("--epms", type=int, default=2, help="number of EPMs, 1..6 (default 2)")
    parser.add_argument("--seconds", type=float, default=20.0, help="duration in s (default 20)")
    parser.add_argument("--rate", type=float, default=rig.rate, help=f"sample rate in Hz (default {rig.rate:g})")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--motion", choices=MOTIONS, default="static", help="sensor motion (default static)")
    parser.add_argument("--drift-speed", type=float, default=0.1, help="drift: linear speed in mm/s (default 0.1)")
    parser.add_argument("--drift-rate", type=float, default=2.0, help="drift: angular speed in deg/s (default 2)")
    parser.add_argument("--spike-size", type=float, default=50.0, help="spike: excursion in mm (default 50)")
    parser.add_argument("--spike-duration", type=float, default=2.0, help="spike: duration in s (default 2)")
    parser.add_argument("--errors", choices=sorted(rig.error_budgets), default="none",
                        help="error budget from rig.toml (default none: noise only)")
    parser.add_argument("--position", type=float, nargs=3, metavar=("X", "Y", "Z"),
                        help="sensor position in m, world frame (default random in the workspace)")


def spec_from_args(args):
    motion = MotionSpec(
        kind=args.motion,
        linear_velocity=args.drift_speed * 1e-3,
        angular_velocity=np.radians(args.drift_rate),
        spike_size=args.spike_size * 1e-3,
        spike_duration=args.spike_duration,
    )
    return SimulationSpec(
        n_epms=args.epms, seconds=args.seconds, rate=args.rate, seed=args.seed, motion=motion,
        errors=args.errors, position=None if args.position is None else np.array(args.position),
    )


def run(args):
    recording = simulate(spec_from_args(args))
    write_recording(args.out, recording)
    saturated = int(np.count_nonzero(recording.mag_saturated))
    print(f"wrote {args.out}: {recording.n_samples} samples at {args.rate:g} Hz, {recording.n_epms} EPMs, "
          f"motion {args.motion}, errors {args.errors}, {saturated} saturated magnetometer samples")
    return 0
