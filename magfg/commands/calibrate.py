"""magfg calibrate: the sensors from bench data (--mag-pairs FILE.csv --accel-static FILE.csv --out cal.toml),
or the whole rig from a session (--rig-session CAL.h5 [MORE.h5 …] --out RIG.toml)."""

import csv
from pathlib import Path

import numpy as np

from magfg.calibration.sensors import Calibration, fit_accel, fit_mag, save_calibration
from magfg.commands.arguments import add_rig_option, finite, output_file, positive_int, rig_from_args

MAG_COLUMNS = ("bx_applied_T", "by_applied_T", "bz_applied_T", "bx_reading_T", "by_reading_T", "bz_reading_T")
ACCEL_COLUMNS = ("ax_mps2", "ay_mps2", "az_mps2")


SENSOR_OPTIONS = ("mag_pairs", "accel_static", "gravity")
RIG_OPTIONS = ("rig_session", "rig", "budget", "poses")


def configure(parser):
    parser.add_argument(
        "--mag-pairs",
        metavar="FILE.csv",
        help="Hall calibration pairs, one row each, header " + ",".join(MAG_COLUMNS)
        + ": the known applied field and the raw sensor reading, T, sensor frame",
    )
    parser.add_argument(
        "--accel-static",
        metavar="FILE.csv",
        help="static accelerometer readings, one pose (or sample) a row, header " + ",".join(ACCEL_COLUMNS)
        + ": m/s², sensor frame; include each axis pointing up and down",
    )
    parser.add_argument("--out", required=True, metavar="cal.toml|RIG.toml",
                        help="sensor calibration file to write (TOML), or with --rig-session the calibrated rig file")
    parser.add_argument(
        "--gravity", type=finite, default=None, metavar="M_PER_S2", help="|g| at the bench, m/s² (default: the rig's)"
    )
    parser.add_argument("--rig-session", nargs="+", default=None, metavar="CAL.h5",
                        help="calibrate the rig (EPM registration and moments, Hall matrix and offset, accelerometer "
                             "bias) from these recordings of one rig: tracked (truth/ poses) or, with --poses, a "
                             "tour of static poses; instead of --mag-pairs/--accel-static")
    add_rig_option(parser)
    parser.add_argument("--budget", default=None, metavar="NAME",
                        help="--rig-session only: the rig file's error budget whose σ are the priors (default realistic)")
    parser.add_argument("--poses", type=positive_int, default=None, metavar="K",
                        help="--rig-session only: the recordings have no truth; each is a tour of K static poses "
                             "of equal dwells, solved as unknowns (self-calibration, at least 3 poses)")


def read_columns(path, columns):
    """(rows, len(columns)) floats from a UTF-8 CSV (byte-order mark allowed) with a header naming ``columns``.

    Columns may come in any order; extra columns are ignored.
    """
    try:
        with Path(path).open(newline="", encoding="utf-8-sig") as handle:
            reader = csv.reader(handle)
            header = [name.strip() for name in next(reader, [])]
            missing = [c for c in columns if c not in header]
            if missing:
                raise ValueError(f"{path}: missing column(s) {', '.join(missing)}; "
                                 f"the header must name {', '.join(columns)}")
            index = [header.index(c) for c in columns]
            rows = []
            for line, row in enumerate(reader, start=2):
                if not row:
                    continue
                try:
                    rows.append([float(row[i]) for i in index])
                except (IndexError, ValueError):
                    raise ValueError(f"{path}, line {line}: expected numbers in {', '.join(columns)}, got {row}") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text ({exc})") from None
    return np.array(rows, dtype=float).reshape(-1, len(columns))


def _given(args, names):
    return ["--" + n.replace("_", "-") for n in names if getattr(args, n) is not None]


def run(args):
    """Check which mode the options ask for, then run it."""
    sensor, rig_session = _given(args, SENSOR_OPTIONS), _given(args, RIG_OPTIONS)
    if args.rig_session is not None:
        if sensor:
            raise ValueError(f"{', '.join(sensor)} calibrate the sensors from bench data, --rig-session the whole "
                             "rig from recordings: choose one mode")
        return run_rig_session(args)
    if rig_session:
        raise ValueError(f"{', '.join(rig_session)} appl{'ies' if len(rig_session) == 1 else 'y'} to --rig-session "
                         "only: give the session's recordings, or leave them out")
    missing = [f for f, v in (("--mag-pairs", args.mag_pairs), ("--accel-static", args.accel_static)) if v is None]
    if missing:
        raise ValueError(f"give {' and '.join(missing)} (sensor calibration from bench data), or --rig-session "
                         "CAL.h5 … (rig calibration from recordings)")
    return run_sensors(args)


def run_sensors(args):
    output_file(args.out, "--out", inputs=[args.mag_pairs, args.accel_static])
    pairs = read_columns(args.mag_pairs, MAG_COLUMNS)
    static = read_columns(args.accel_static, ACCEL_COLUMNS)
    cal = Calibration(mag=fit_mag(pairs[:, :3], pairs[:, 3:]), accel=fit_accel(static, args.gravity))
    save_calibration(args.out, cal)
    m, a = cal.mag, cal.accel
    print(f"Hall sensor: {m.samples} pairs, offset {np.round(m.offset_T * 1e6, 2)} µT, "
          f"rms residual {m.rms_residual_T * 1e6:.3f} µT")
    print(f"accelerometer: {a.samples} readings, offset {np.round(a.offset_mps2, 4)} m/s², "
          f"scale {np.round(a.scale, 5)}, rms |a| - |g| {a.rms_residual_mps2:.4f} m/s²")
    print(f"wrote {args.out}")
    return 0


def run_rig_session(args):
    """Solve the rig calibration, print it, write the rig file with its [calibration]."""
    from magfg.calibration.rig_session import calibrate_rig
    from magfg.core.rig import rig_file
    from magfg.io.recording import read_recording
    from magfg.io.rig_file import write_calibrated_rig

    output_file(args.out, "--out", inputs=[*args.rig_session, args.rig])
    rig = rig_from_args(args)
    recordings = [read_recording(path) for path in args.rig_session]
    result = calibrate_rig(recordings, rig, budget=args.budget or "realistic", poses=args.poses)
    print(rig_session_report(result, args.rig_session))
    rig_text = Path(args.rig or rig_file()).read_text()
    write_calibrated_rig(args.out, rig_text, result.calibration, result.field_relative_error,
                         result.axis_rotation_vectors, sessions=[str(Path(p).resolve()) for p in args.rig_session])
    print(f"wrote {args.out}")
    return 0


def rig_session_report(result, paths):
    """The calibration as text: each parameter with its posterior σ and prior σ, what stays at its prior."""
    lines = [f"rig calibration from {len(paths)} recording(s), {result.poses} pose(s), {result.samples_used} usable "
             f"samples ({result.iterations} LM iterations)"]
    for path, account in zip(paths, result.accounts):
        lines.append(f"  {path}: {account.summary()}")
    lines.append(f"  {'parameter':32s} {'value':>10s} {'± σ':>9s} {'prior σ':>9s}")
    for p in result.parameters:
        flag = "" if p.determined else "  (not determined: left at its prior)"
        lines.append(f"  {p.name:32s} {p.value:10.4f} {p.sigma:9.4f} {p.prior_sigma:9.4f} {p.unit}{flag}")
    lines.append(f"determined {result.determined_directions} of {result.directions} parameter directions; "
                 f"not determined: {', '.join(result.undetermined) or 'none'}")
    lines.append("  (no session determines a common scale of the Hall gain and every moment, only their ratios; "
                 "nor, without truth, a common shift of every EPM centre)")
    lines.append(f"residual relative field error after calibration (beyond sensor noise): "
                 f"{100 * result.field_relative_error:.3f} % (written as field_relative_error); "
                 f"χ²/dof {result.reduced_chi2:.2f}")
    return "\n".join(lines)
