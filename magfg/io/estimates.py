"""The estimate CSV contract.

Header ``t,x,y,z,qw,qx,qy,qz,quality`` then the 21 covariance columns (upper triangle of
the 6 × 6 covariance in ξ = [ω, v], rad² and m²; empty cells when unknown); one row per
estimate; ``t`` is the time (s) of the last sample used; position (m) and quaternion
(w, x, y, z) are world from sensor; ``quality`` is one of ``magfg.core.estimate.QUALITIES``.

``EstimateCsvWriter`` writes and flushes row by row, so a run that is killed leaves a
readable prefix; ``write_estimates_csv`` writes a whole list.
"""

import csv
import math

import numpy as np

from magfg.core.estimate import QUALITIES

CSV_HEADER = ["t", "x", "y", "z", "qw", "qx", "qy", "qz"]
QUALITY_COLUMN = "quality"
TANGENT_NAMES = ["wx", "wy", "wz", "vx", "vy", "vz"]
COVARIANCE_HEADER = [f"cov_{a}_{b}" for i, a in enumerate(TANGENT_NAMES) for b in TANGENT_NAMES[i:]]
FULL_HEADER = CSV_HEADER + [QUALITY_COLUMN] + COVARIANCE_HEADER
_UPPER = np.triu_indices(6)


class EstimateCsvWriter:
    """Append estimates to a CSV file one flushed row at a time (a context manager)."""

    def __init__(self, path):
        self.path = path
        self.rows = 0
        self._file = open(path, "w", newline="", encoding="utf-8")
        self._writer = csv.writer(self._file)
        self._writer.writerow(FULL_HEADER)
        self._file.flush()

    def write(self, estimate):
        row = [repr(float(estimate.t))]  # exact: session clocks reach 1e5 s and more
        row += [f"{v:.9g}" for v in (*estimate.position, *estimate.quaternion_wxyz)]
        row.append(estimate.quality)
        if estimate.covariance is None:
            row += [""] * len(COVARIANCE_HEADER)
        else:
            row += [f"{v:.9g}" for v in np.asarray(estimate.covariance)[_UPPER]]
        self._writer.writerow(row)
        self._file.flush()
        self.rows += 1

    def close(self):
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_estimates_csv(path, estimates):
    """Write ``estimates`` to ``path`` in the CSV contract."""
    with EstimateCsvWriter(path) as writer:
        for estimate in estimates:
            writer.write(estimate)


def _number(text, path, line, column):
    if text == "":
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{path}, line {line}: column {column!r} is {text!r}, not a number") from None


def read_estimates_csv(path, with_quality=False):
    """Read an estimate CSV back as (t (K,), position (K, 3), quaternion_wxyz (K, 4)).

    With ``with_quality`` also the (K,) array of quality strings (``ok`` for files that
    predate the column). A byte-order mark is accepted; a missing column or a cell that
    is not a number is a ValueError naming the file, line and column.
    """
    with open(path, newline="", encoding="utf-8-sig") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            raise ValueError(f"{path}: empty file, not a magfg estimate CSV")
        header = [h.strip() for h in header]
        missing = [c for c in CSV_HEADER if c not in header]
        if missing:
            raise ValueError(f"{path}: not a magfg estimate CSV, missing columns {missing}")
        index = [header.index(c) for c in CSV_HEADER]
        quality_index = header.index(QUALITY_COLUMN) if QUALITY_COLUMN in header else None
        values, qualities = [], []
        for line, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) < len(header):
                raise ValueError(f"{path}, line {line}: {len(row)} cells, the header has {len(header)}")
            values.append([_number(row[i].strip(), path, line, c) for i, c in zip(index, CSV_HEADER)])
            quality = row[quality_index].strip() if quality_index is not None else "ok"
            if quality not in QUALITIES:
                raise ValueError(f"{path}, line {line}: quality {quality!r} is not one of {QUALITIES}")
            qualities.append(quality)
    data = np.array(values, dtype=float).reshape(-1, 8)
    out = (data[:, 0], data[:, 1:4], data[:, 4:8])
    return out + (np.array(qualities, dtype=str),) if with_quality else out
