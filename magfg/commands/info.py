"""magfg info REC.h5: what a recording holds, in words."""

import numpy as np

from magfg.io.recording import read_recording


def configure(parser):
    parser.add_argument("recording", help="a magfg recording (.h5)")


def describe(recording):
    """Lines of plain text describing ``recording``."""
    t = recording.t
    n = recording.n_samples
    rate = (n - 1) / (t[-1] - t[0]) if n > 1 else float("nan")
    field = np.linalg.norm(recording.mag, axis=1)
    accel = np.linalg.norm(recording.accel, axis=1)
    lines = [
        f"{n} samples over {t[-1] - t[0]:.2f} s (mean rate {rate:.2f} Hz), starting at t = {t[0]:.3f} s",
        f"{recording.n_epms} EPM(s), moments {', '.join(f'{m:.1f}' for m in recording.epm_moment)} A·m²",
        f"field magnitude {1e3 * field.min():.3f} .. {1e3 * field.max():.3f} mT (median {1e3 * np.median(field):.3f} mT)",
        f"specific force magnitude {accel.min():.3f} .. {accel.max():.3f} m/s² (gravity {np.linalg.norm(recording.gravity):.3f} m/s²)",
    ]
    for j in range(recording.n_epms):
        p = recording.epm_position[:, j]
        travel = np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))
        lines.append(f"EPM {j + 1}: centre within {p.min(0).round(3)} .. {p.max(0).round(3)} m, travels {travel:.2f} m")
    for name in ("mag_saturated", "accel_saturated"):
        count = int(np.count_nonzero(recording.flags(name)))
        lines.append(f"{count} samples flagged {name.replace('_', ' ')}")
    lines.append("gyroscope: " + ("present" if recording.gyro is not None else "absent"))
    if recording.has_truth:
        p = recording.truth_position
        moved = float(np.max(np.linalg.norm(p - p[0], axis=1)))
        lines.append(f"truth present: starts at {p[0].round(4)} m, moves at most {1e3 * moved:.2f} mm from there")
    else:
        lines.append("no truth")
    for key, value in sorted(recording.attrs.items()):
        lines.append(f"attribute {key} = {value}")
    return lines


def run(args):
    recording = read_recording(args.recording)
    print(f"{args.recording}: magfg recording")
    for line in describe(recording):
        print("  " + line)
    return 0
