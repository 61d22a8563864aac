"""magfg calibrate --mag-pairs FILE.csv --accel-static FILE.csv --out cal.toml."""

import csv
from pathlib import Path

import numpy as np

from magfg.calibration.sensors import Calibration, fit_accel, fit_mag, save_calibration
from magfg.commands.arguments import finite, output_file

MAG_COLUMNS = ("bx_applied_T", "by_applied_T", "bz_applied_T", "bx_reading_T", "by_reading_T", "bz_reading_T")
ACCEL_COLUMNS = ("ax_mps2", "ay_mps2", "az_mps2")


def configure(parser):
    parser.add_argument(
        "--mag-pairs",
        required=True,
        metavar="FILE.csv",
        help="Hall calibration pairs, one row each, header " + ",".join(MAG_COLUMNS)
        + ": the known applied field and the raw sensor reading, T, sensor frame",
    )
    parser.add_argument(
        "--accel-static",
        required=True,
        metavar="FILE.csv",
        help="static accelerometer readings, one pose (or sample) a row, header " + ",".join(ACCEL_COLUMNS)
        + ": m/s², sensor frame; include each axis pointing up and down",
    )
    parser.add_argument("--out", required=True, metavar="cal.toml", help="calibration file to write (TOML)")
    parser.add_argument(
        "--gravity", type=finite, default=None, metavar="M_PER_S2", help="|g| at the bench, m/s² (default: the rig's)"
    )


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


def run(args):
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
