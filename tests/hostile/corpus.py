"""A seeded corpus of hostile recordings: short simulated recordings, each mutated one way.

Item ``index`` of corpus ``seed`` is fully determined by ``(seed, index)``: its kind is
``KINDS[index % len(KINDS)]`` (so any ``len(KINDS)`` consecutive items span every kind) and
everything random — the base recording (m = 1..3 EPMs, 3–5 s, noise only or the realistic
error budget, static or drifting sensor, a random pose) and the mutation's details — comes
from ``numpy.random.default_rng([seed, index])``.

A file is written as a *layout*: root attributes and ``{HDF5 path: array}`` exactly as
docs/recording-format.md names them, written with h5py alone (not ``write_recording``, which
refuses invalid data). Structural kinds break the layout (missing, extra or mistyped
datasets, bad attributes, truncated bytes); data kinds keep it valid but wrong (arm dropouts,
jumps, huge samples, wrong units, ...). The true pose is kept in memory for every item
(``Item.truth_*``, metres and world-from-sensor quaternions per pristine sample), so an
estimate marked ``ok`` can be judged even when the file's own truth was mutated away.
"""

from dataclasses import dataclass

import h5py
import numpy as np
from scipy.spatial.transform import Rotation

from magfg.core.rig import load_rig
from magfg.sim.sensor_model import draw_errors, read_sensors
from magfg.sim.sensor_motion import MotionSpec
from magfg.sim.simulator import SimulationSpec, simulate

GROUP = object()  # layout value: write an (empty) HDF5 group at this path instead of a dataset
REQUIRED = ("t", "accel", "mag", "epm/position", "epm/axis", "epm/moment")
OPTIONAL = ("truth/position", "truth/orientation", "flags/mag_saturated", "flags/accel_saturated")
PER_SAMPLE = ("t", "accel", "mag", "epm/position", "epm/axis") + OPTIONAL
GRAVITY_STANDARD = 9.80665  # m/s² per g


@dataclass
class Item:
    """One corpus entry: what was done, the file layout, and the truth to judge against."""

    seed: int
    index: int
    kind: str
    detail: str  # the mutation in words (which dataset, how much, where)
    base: str  # the base recording in words
    static: bool  # the sensor did not move (batch --static applies)
    attrs: dict  # root attributes to write
    datasets: dict  # HDF5 path -> array (or GROUP)
    truth_t: np.ndarray  # (N,) s, pristine sample times
    truth_position: np.ndarray  # (N, 3) m, world
    truth_orientation: np.ndarray  # (N, 4) w, x, y, z, world from sensor
    truncate_to: float | None = None  # fraction of the file's bytes to keep (truncated_file)


def _base(rng):
    """A short simulated recording as a layout, and a description and the static flag."""
    n_epms = int(rng.integers(1, 4))
    seconds = float(rng.uniform(3.0, 5.0))
    errors = str(rng.choice(["none", "realistic"]))
    motion = str(rng.choice(["static", "drift"]))
    sim_seed = int(rng.integers(2**31))
    rec = simulate(SimulationSpec(n_epms=n_epms, seconds=seconds, seed=sim_seed, errors=errors,
                                  motion=MotionSpec(kind=motion)))
    attrs = {"format": "magfg-recording", "version": 1, "gravity": np.asarray(rec.gravity, dtype=float),
             "source": "magfg hostile corpus", "seed": sim_seed, "motion": motion, "errors": errors}
    datasets = {
        "t": rec.t, "accel": rec.accel, "mag": rec.mag, "epm/position": rec.epm_position,
        "epm/axis": rec.epm_axis, "epm/moment": rec.epm_moment, "truth/position": rec.truth_position,
        "truth/orientation": rec.truth_orientation, "flags/mag_saturated": rec.mag_saturated,
        "flags/accel_saturated": rec.accel_saturated,
    }
    base = f"m={n_epms} {seconds:.1f}s errors={errors} motion={motion} sim_seed={sim_seed}"
    return attrs, {k: np.array(v) for k, v in datasets.items()}, base, motion == "static"


def _block(rng, n, lo, hi):
    """A random contiguous sample range of length lo..hi inside 0..n (as a slice)."""
    length = int(min(n, rng.integers(lo, hi + 1)))
    start = int(rng.integers(0, n - length + 1))
    return slice(start, start + length)


# --- structural mutations: the file is malformed --------------------------------------------

def _missing_dataset(rng, attrs, ds, item):
    what = str(rng.choice(REQUIRED + ("attr:format", "attr:version", "attr:gravity")))
    if what.startswith("attr:"):
        del attrs[what[5:]]
    else:
        del ds[what]
    return f"removed {what}"


def _extra_dataset(rng, attrs, ds, item):
    n = len(ds["t"])
    ds["notes/extra"] = rng.normal(size=(n, 7))
    ds["unknown"] = np.array([b"hello"])
    attrs["operator"] = "hostile"
    attrs["calibration"] = np.arange(5.0)
    return "added datasets notes/extra, unknown and attributes operator, calibration (file otherwise valid)"


def _wrong_dtype(rng, attrs, ds, item):
    path = str(rng.choice(REQUIRED))
    how = str(rng.choice(["bytes", "complex", "int", "float16", "compound"]))
    value = ds[path]
    if how == "bytes":
        ds[path] = np.char.mod("%.9g", value).astype("S")
    elif how == "complex":
        ds[path] = value.astype(complex) + 1e-3j
    elif how == "int":
        ds[path] = np.round(value).astype(np.int64)
    elif how == "float16":
        ds[path] = value.astype(np.float16)
    else:
        flat = np.asarray(value, dtype=float).reshape(len(value), -1)
        ds[path] = np.array([(row[0], row.tolist()) for row in flat],
                            dtype=[("a", float), ("b", float, (flat.shape[1],))])
    return f"{path} stored as {how}"


def _wrong_shape(rng, attrs, ds, item):
    path = str(rng.choice(REQUIRED))
    value = ds[path]
    how = str(rng.choice(["transposed", "one_row_less", "extra_column", "extra_axis", "scalar"]))
    if how == "transposed":
        ds[path] = value.T.copy() if value.ndim > 1 else value[None, :]
    elif how == "one_row_less":
        ds[path] = value[:-1]
    elif how == "extra_column":
        ds[path] = np.concatenate([value, value[..., :1]], axis=-1) if value.ndim > 1 else np.stack([value, value], -1)
    elif how == "extra_axis":
        ds[path] = value[..., None]
    else:
        ds[path] = np.asarray(value.flat[0])
    return f"{path} {how}: shape {np.shape(ds[path])} instead of {value.shape}"


def _truncated_file(rng, attrs, ds, item):
    item.truncate_to = float(rng.uniform(0.05, 0.98))
    return f"file cut to {100 * item.truncate_to:.0f} % of its bytes"


def _bad_attribute(rng, attrs, ds, item):
    choices = {
        "version=[1, 1]": ("version", np.array([1, 1])),
        "version='1'": ("version", "1"),
        "version=2": ("version", 2),
        "version=1.5": ("version", 1.5),
        "version=NaN": ("version", np.nan),
        "format='magfg-recordin'": ("format", "magfg-recordin"),
        "format=[bytes]": ("format", np.array([b"magfg-recording"])),
        "gravity='down'": ("gravity", "down"),
        "gravity=[0, -9.81]": ("gravity", np.array([0.0, -9.81])),
        "gravity=[0, 0, -1] (in g)": ("gravity", np.array([0.0, 0.0, -1.0])),
        "gravity=[0, 0, NaN]": ("gravity", np.array([0.0, 0.0, np.nan])),
        "gravity=[[0, 0, -9.81]]": ("gravity", np.array([[0.0, 0.0, -9.81]])),
    }
    label = str(rng.choice(sorted(choices)))
    key, value = choices[label]
    attrs[key] = value
    return label


def _flags_malformed(rng, attrs, ds, item):
    path = str(rng.choice(["flags/mag_saturated", "flags/accel_saturated"]))
    n = len(ds["t"])
    how = str(rng.choice(["nan_float", "strings", "half_float", "int_2", "shape_n1"]))
    if how == "nan_float":
        ds[path] = np.full(n, np.nan)
    elif how == "strings":
        ds[path] = np.array([b"False"] * n)
    elif how == "half_float":
        ds[path] = np.full(n, 0.5)
    elif how == "int_2":
        ds[path] = np.full(n, 2, dtype=np.int64)
    else:
        ds[path] = np.zeros((n, 1), dtype=bool)
    return f"{path} {how}"


def _dataset_as_group(rng, attrs, ds, item):
    path = str(rng.choice(("t", "accel", "mag", "epm/moment")))
    ds[path] = GROUP
    return f"{path} is a group"


def _empty(rng, attrs, ds, item):
    for path in PER_SAMPLE:
        if path in ds:
            ds[path] = ds[path][:0]
    return "zero samples"


# --- data mutations: the file is valid but the data are wrong --------------------------------

def _arm_dropout_zeros(rng, attrs, ds, item):
    pos = ds["epm/position"]
    arm = int(rng.integers(pos.shape[1]))
    span = _block(rng, len(pos), 10, 40)
    pos[span, arm] = 0.0
    return f"arm {arm} reports position (0, 0, 0) for samples {span.start}..{span.stop - 1}"


def _epm_pose_jump(rng, attrs, ds, item):
    pos = ds["epm/position"]
    arm = int(rng.integers(pos.shape[1]))
    step = rng.normal(size=3)
    step *= rng.uniform(0.05, 0.30) / np.linalg.norm(step)
    how = str(rng.choice(["one_sample", "block", "to_end"]))
    n = len(pos)
    span = {"one_sample": _block(rng, n, 1, 1), "block": _block(rng, n, 10, 60)}.get(how)
    if span is None:
        span = slice(int(rng.integers(n // 4, n)), n)
    pos[span, arm] += step
    return f"arm {arm} position jumps by {1e3 * np.linalg.norm(step):.0f} mm over samples {span.start}..{span.stop - 1}"


def _huge_mag_sample(rng, attrs, ds, item):
    mag = ds["mag"]
    count = int(rng.choice([1, 1, 3]))
    where = rng.choice(len(mag), size=min(count, len(mag)), replace=False)
    size = float(rng.uniform(0.5, 0.99))
    direction = rng.normal(size=3)
    mag[where] = size * direction / np.max(np.abs(direction))
    return f"{count} mag sample(s) at {sorted(where.tolist())} set to {size:.2f} T on the largest axis"


def _nan_samples(rng, attrs, ds, item):
    path = str(rng.choice(["mag", "accel", "epm/position", "t"]))
    value = ds[path]
    index = int(rng.integers(len(value)))
    bad = float(rng.choice([np.nan, np.inf, -np.inf]))
    if value.ndim == 1:
        value[index] = bad
    else:
        value[index].flat[int(rng.integers(value[index].size))] = bad
    return f"{path}[{index}] holds {bad}"


def _saturated_all(rng, attrs, ds, item):
    which = str(rng.choice(["mag", "accel", "both"]))
    n = len(ds["t"])
    for name in (["mag", "accel"] if which == "both" else [which]):
        ds[f"flags/{name}_saturated"] = np.ones(n, dtype=bool)
    return f"every {which} reading flagged saturated"


def _epm_static(rng, attrs, ds, item):
    rig = load_rig()
    n = len(ds["t"])
    epm_position = np.broadcast_to(ds["epm/position"][:1], ds["epm/position"].shape).copy()
    epm_axis = np.broadcast_to(ds["epm/axis"][:1], ds["epm/axis"].shape).copy()
    rotation = Rotation.from_quat(ds["truth/orientation"], scalar_first=True).as_matrix()
    errors = draw_errors(rig.error_budget(attrs["errors"]), epm_position.shape[1], rng)
    readings = read_sensors(rig, rotation, ds["truth/position"], epm_position, epm_axis, ds["epm/moment"], errors, rng)
    ds.update({"epm/position": epm_position, "epm/axis": epm_axis, "accel": readings["accel"], "mag": readings["mag"],
               "flags/mag_saturated": readings["mag_saturated"], "flags/accel_saturated": readings["accel_saturated"]})
    return f"EPMs never move over {n} samples (readings re-simulated, consistent)"


def _field_zero(rng, attrs, ds, item):
    ds["mag"][:] = 0.0
    return "mag all zero"


def _field_sign_flipped(rng, attrs, ds, item):
    ds["mag"] *= -1.0
    return "mag sign-flipped"


def _moment_small(rng, attrs, ds, item):
    ds["epm/moment"] /= 1000.0
    return f"epm/moment 1000x too small ({ds['epm/moment'][0]:.3g} A·m²)"


def _accel_zero_block(rng, attrs, ds, item):
    span = _block(rng, len(ds["accel"]), 20, 60)
    ds["accel"][span] = 0.0
    return f"accel exactly zero for samples {span.start}..{span.stop - 1}"


def _accel_in_g(rng, attrs, ds, item):
    ds["accel"] /= GRAVITY_STANDARD
    return "accel written in g"


def _mag_in_mT(rng, attrs, ds, item):
    ds["mag"] *= 1000.0
    return f"mag written in mT (max {np.max(np.abs(ds['mag'])):.3g})"


def _time_disorder(rng, attrs, ds, item):
    t = ds["t"]
    n = len(t)
    how = str(rng.choice(["duplicate", "swap", "step_back", "reversed"]))
    i = int(rng.integers(1, n - 1))
    if how == "duplicate":
        t[i] = t[i - 1]
    elif how == "swap":
        t[i], t[i + 1] = t[i + 1], t[i]
    elif how == "step_back":
        t[i:] -= 1.0
    else:
        ds["t"] = t[::-1].copy()
    return f"t {how} at sample {i}"


def _short_recording(rng, attrs, ds, item):
    keep = int(rng.integers(1, load_rig().block))
    for path in PER_SAMPLE:
        ds[path] = ds[path][:keep]
    item.truth_t, item.truth_position, item.truth_orientation = (
        item.truth_t[:keep], item.truth_position[:keep], item.truth_orientation[:keep])
    return f"{keep} samples (less than one block)"


def _clean(rng, attrs, ds, item):
    return "unmutated (control)"


STRUCTURAL = {
    "missing_dataset": _missing_dataset, "extra_dataset": _extra_dataset, "wrong_dtype": _wrong_dtype,
    "wrong_shape": _wrong_shape, "truncated_file": _truncated_file, "bad_attribute": _bad_attribute,
    "flags_malformed": _flags_malformed, "dataset_as_group": _dataset_as_group, "empty": _empty,
}
DATA = {
    "clean": _clean, "arm_dropout_zeros": _arm_dropout_zeros, "epm_pose_jump": _epm_pose_jump,
    "huge_mag_sample": _huge_mag_sample, "nan_samples": _nan_samples, "saturated_all": _saturated_all,
    "epm_static": _epm_static, "field_zero": _field_zero, "field_sign_flipped": _field_sign_flipped,
    "moment_small": _moment_small, "accel_zero_block": _accel_zero_block, "accel_in_g": _accel_in_g,
    "mag_in_mT": _mag_in_mT, "time_disorder": _time_disorder, "short_recording": _short_recording,
}
MUTATIONS = {**STRUCTURAL, **DATA}
KINDS = tuple(MUTATIONS)


def make_item(seed, index):
    """Corpus item ``index`` of corpus ``seed`` (deterministic)."""
    kind = KINDS[index % len(KINDS)]
    rng = np.random.default_rng([seed, index])
    attrs, datasets, base, static = _base(rng)
    item = Item(seed=seed, index=index, kind=kind, detail="", base=base, static=static, attrs=attrs,
                datasets=datasets, truth_t=datasets["t"].copy(), truth_position=datasets["truth/position"].copy(),
                truth_orientation=datasets["truth/orientation"].copy())
    item.detail = MUTATIONS[kind](rng, attrs, datasets, item)
    return item


def write_item(item, path):
    """Write ``item``'s layout to ``path`` with h5py (then cut it if the kind says so)."""
    with h5py.File(path, "w") as f:
        for key, value in item.attrs.items():
            f.attrs[key] = value
        for h5path, value in item.datasets.items():
            if value is GROUP:
                f.create_group(h5path)
            else:
                f.create_dataset(h5path, data=value)
    if item.truncate_to is not None:
        with open(path, "r+b") as f:
            size = f.seek(0, 2)
            f.truncate(int(size * item.truncate_to))
    return path
