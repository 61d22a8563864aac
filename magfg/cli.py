"""The ``magfg`` command line: one subcommand per module in ``magfg.commands``."""

import argparse
import importlib
import sys

from magfg import __version__
from magfg.io.recording import RecordingError

COMMANDS = {
    "demo": "Simulate a recording, localize it, print the errors (the built-in example).",
    "simulate": "Simulate a recording of the rig (EPM motion, sensor pose, sensor model).",
    "info": "Describe what a recording holds, in words.",
    "localize": "Estimate the sensor pose from a recording; write the estimate CSV.",
    "calibrate": "Fit Hall-sensor and accelerometer calibration from reference measurements.",
    "study": "Reproduce the paper's studies (observability, conditioning, observers, motion) with figures.",
    "live": "Localize live from the I²C sensors (or emulated chips) and the arms' EPM poses.",
}


def build_parser():
    parser = argparse.ArgumentParser(prog="magfg", description=__doc__)
    parser.add_argument("--version", action="version", version=f"magfg {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, help_text in COMMANDS.items():
        module = importlib.import_module(f"magfg.commands.{name}")
        command = sub.add_parser(name, help=help_text, description=help_text)
        module.configure(command)
        command.set_defaults(run=module.run)
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (RecordingError, ValueError, OSError) as exc:
        print(f"magfg {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"magfg {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
