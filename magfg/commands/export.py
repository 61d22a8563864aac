"""magfg export REC.h5 --bag OUT: a magfg recording as a ROS bag, to play in ROS tools (docs/ros.md)."""

from pathlib import Path

from magfg.commands.arguments import output_file
from magfg.io.rosbag_export import FORMATS, default_topic_map, format_for, write_bag


def configure(parser):
    parser.add_argument("recording", help="a magfg recording (.h5)")
    parser.add_argument("--bag", required=True, metavar="OUT",
                        help="bag to write: a ROS 1 .bag file, or a ROS 2 bag folder (must not exist)")
    parser.add_argument("--format", choices=FORMATS, default=None,
                        help="bag format (default ros1 for a name ending in .bag, else ros2-mcap)")


def run(args):
    from magfg.io.recording import read_recording

    if Path(args.bag).exists():  # checked first: a ROS 2 bag is a folder
        raise ValueError(f"--bag {args.bag} exists; a bag is never overwritten: remove it or write elsewhere")
    output_file(args.bag, "--bag", inputs=[args.recording])
    recording = read_recording(args.recording)
    fmt = args.format or format_for(args.bag)
    flags = write_bag(args.bag, recording, fmt)
    topics = default_topic_map(recording.n_epms, recording.has_truth)
    print(f"{args.recording} -> {args.bag} ({fmt}, {recording.n_samples} samples)")
    print(f"  topics: imu {topics.imu_topic}, magnetic field {topics.mag_topic}, EPM poses {', '.join(topics.epm_topics)}"
          + (f", truth {topics.truth_topic}" if topics.truth_topic else ""))
    if flags:
        print(f"  {flags} saturation flag(s) not written: sensor_msgs messages have no field for them")
    return 0
