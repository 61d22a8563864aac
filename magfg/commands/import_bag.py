"""magfg import BAG --out REC.h5: a ROS 1 or ROS 2 bag (sqlite3, MCAP) as a magfg recording (docs/ros.md)."""

from magfg.commands.arguments import add_rig_option, output_file, positive, rig_from_args


def configure(parser):
    parser.add_argument("bag", help="a ROS 1 .bag file or a ROS 2 bag folder (sqlite3 or MCAP storage)")
    parser.add_argument("--out", required=True, metavar="REC.h5", help="recording to write")
    parser.add_argument("--imu-topic", metavar="T", help="sensor_msgs/Imu topic (accelerometer, gyroscope)")
    parser.add_argument("--mag-topic", metavar="T", help="sensor_msgs/MagneticField topic (in T)")
    parser.add_argument("--epm-topic", action="append", default=[], metavar="T",
                        help="an EPM's PoseStamped / PoseWithCovarianceStamped / TransformStamped topic, or "
                             "/tf:FRAME; once per EPM, in EPM order")
    parser.add_argument("--epm-axis", choices=("x", "y", "z"), default=None,
                        help="body axis of the EPM pose frames along the magnetisation (default z)")
    parser.add_argument("--moment", type=positive, action="append", default=[], metavar="A_M2",
                        help="an EPM's dipole moment in A·m², once per EPM (default the rig file's)")
    parser.add_argument("--truth-topic", metavar="T", help="the tracker's pose topic, stored as truth/ (optional)")
    parser.add_argument("--tolerance", type=positive, default=None, metavar="S",
                        help="largest time in s from a magnetometer stamp to the IMU and pose stamps used (default 0.02)")
    parser.add_argument("--config", metavar="MAP.toml", help="the same keys in a TOML file (flags override it)")
    add_rig_option(parser)


def run(args):
    from magfg.commands.info import describe
    from magfg.io.recording import write_recording
    from magfg.io.rosbag_import import import_bag
    from magfg.io.rosbag_topics import read_topic_file, topic_map

    output_file(args.out, "--out", inputs=[args.bag, args.config])
    rig = rig_from_args(args)
    keys = read_topic_file(args.config) if args.config else {}
    topics = topic_map(keys, imu_topic=args.imu_topic, mag_topic=args.mag_topic, epm_topics=args.epm_topic,
                       epm_axis=args.epm_axis, moments=args.moment, truth_topic=args.truth_topic,
                       tolerance=args.tolerance)
    recording, report = import_bag(args.bag, topics, rig)
    write_recording(args.out, recording)
    print(f"{args.bag} -> {args.out}")
    for line in report.lines():
        print("  " + line)
    for line in describe(recording):
        print("  " + line)
    return 0
