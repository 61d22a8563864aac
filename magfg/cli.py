"""The ``magfg`` command line: one subcommand per module in ``magfg.commands``.

Start-up is cheap: the commands are listed here with their one-line help, and only the
chosen command's module is imported (it imports its heavy dependencies itself).
"""

import argparse
import importlib
import os
import signal
import sys

from magfg import __version__

COMMANDS = {
    "demo": "Simulate a recording, localize it, print the errors (the built-in example).",
    "simulate": "Simulate a recording of the rig (EPM motion, sensor pose, sensor model).",
    "info": "Describe what a recording holds, in words.",
    "localize": "Estimate the sensor pose from a recording; write the estimate CSV.",
    "calibrate": "Fit Hall-sensor and accelerometer calibration from reference measurements.",
    "study": "Reproduce the paper's studies (observability, conditioning, observers, motion) with figures.",
    "live": "Localize live from the I²C sensors (or emulated chips) and the arms' EPM poses.",
    "import": "Import a ROS 1 or ROS 2 bag (IMU, magnetic field, EPM and tracker poses) as a recording.",
    "export": "Export a recording as a ROS 1 or ROS 2 bag.",
    "plot": "Plot a recording and its estimates: errors with ±3σ, 3D paths, field, quality (PNG and SVG).",
}
MODULES = {"import": "import_bag"}  # commands whose module name differs (``import`` is a Python keyword)

EXIT_BROKEN_PIPE = 128 + signal.SIGPIPE  # what a shell reports for a process that SIGPIPE ended


def chosen_command(argv):
    """The subcommand named in ``argv`` (the first word that is not an option), or None."""
    word = next((a for a in argv if not a.startswith("-")), None)
    return word if word in COMMANDS else None


def build_parser(command=None):
    """The ``magfg`` parser; only ``command``'s module is imported and its options configured."""
    parser = argparse.ArgumentParser(prog="magfg", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"magfg {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, help_text in COMMANDS.items():
        command_parser = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            module = importlib.import_module(f"magfg.commands.{MODULES.get(name, name)}")
            module.configure(command_parser)
            command_parser.set_defaults(run=module.run)
    return parser


def _run(argv):
    args = build_parser(chosen_command(argv)).parse_args(argv)
    try:
        return args.run(args)
    except BrokenPipeError:
        raise
    except (ValueError, OSError) as exc:  # RecordingError and CalibrationError are ValueErrors
        print(f"magfg {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"magfg {args.command}: interrupted", file=sys.stderr)
        return 130


def main(argv=None):
    """Run ``magfg`` with ``argv`` (default: the process's); return the exit status.

    A reader that closes standard output early (``magfg info rec.h5 | head -1``) ends the
    run quietly with status 128 + SIGPIPE, as it would end ``cat``.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        try:
            return _run(argv)
        finally:
            sys.stdout.flush()  # a closed pipe shows up here, not at interpreter exit
    except BrokenPipeError:
        # Python flushes stdout again at exit: point it at /dev/null so that flush is quiet.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return EXIT_BROKEN_PIPE


if __name__ == "__main__":
    sys.exit(main())
