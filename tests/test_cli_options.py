"""Every option of every command (but ``live``, tested in test_live) is exercised, and does what it says.

``test_every_option_appears_in_a_test_invocation`` reads the test modules and finds each
option of each command in an argv literal (a list that starts with the command's name),
so an option added without a test fails here.
"""

import argparse
import ast
import importlib
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from magfg.core.rig import load_rig
from magfg.calibration.sensors import load_calibration
from magfg.cli import COMMANDS, MODULES, main
from magfg.commands import calibrate, study
from magfg.io.estimates import read_estimates_csv
from magfg.io.recording import read_recording

TESTED_ELSEWHERE = {"live"}  # tests/test_live.py runs every live option against the emulated rig
TESTS = Path(__file__).parent


def configured(name):
    parser = argparse.ArgumentParser(prog=f"magfg {name}")
    importlib.import_module(f"magfg.commands.{MODULES.get(name, name)}").configure(parser)
    return parser


def flags_of(parser):
    return {max(a.option_strings, key=len) for a in parser._actions if a.option_strings and a.dest != "help"}


def subparsers_of(parser):
    return next(a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction))


def command_options():
    """{command: flags}; each study is its own command ``study NAME``, with the options shared by all studies
    listed once under ``study``."""
    options = {}
    for name in set(COMMANDS) - TESTED_ELSEWHERE:
        parser = configured(name)
        if name != "study":
            options[name] = flags_of(parser)
            continue
        studies = {f"study {sub}": flags_of(p) for sub, p in subparsers_of(parser).items()}
        shared = set.intersection(*studies.values())
        options["study"] = shared
        options.update({key: flags - shared for key, flags in studies.items()})
    return options


def invoked_options():
    """{command: flags} found in argv literals of the test modules: lists whose first item names a command
    (``["localize", path, "--lag", "1"]``) or, for the study parser alone, a study (``["observer", "--poses", "3"]``)."""
    studies = set(subparsers_of(configured("study")))
    found = {}
    for module in TESTS.glob("test_*.py"):
        for node in ast.walk(ast.parse(module.read_text())):
            if not isinstance(node, (ast.List, ast.Tuple)) or not node.elts:
                continue
            words = [e.value if isinstance(e, ast.Constant) and isinstance(e.value, str) else None for e in node.elts]
            if words[0] == "study" and len(words) > 1 and words[1] in studies:
                keys = ["study", f"study {words[1]}"]
            elif words[0] in studies:
                keys = ["study", f"study {words[0]}"]
            elif words[0] in COMMANDS:
                keys = [words[0]]
            else:
                continue
            flags = {w.split("=")[0] for w in words if w and w.startswith("--")}
            for key in keys:
                found.setdefault(key, set()).update(flags)
    return found


def test_every_option_appears_in_a_test_invocation():
    invoked = invoked_options()
    missing = {command: sorted(flags - invoked.get(command, set())) for command, flags in command_options().items()}
    missing = {command: flags for command, flags in missing.items() if flags}
    assert not missing, f"options no test invokes: {missing}"


def test_the_option_census_sees_known_invocations():
    """The guard itself: it finds options this module and test_cli use, and each command's options."""
    invoked, options = invoked_options(), command_options()
    assert {"--method", "--out", "--quiet", "--lag", "--static", "--block"} <= invoked["localize"]
    assert {"--spike-size", "--position"} <= options["simulate"] and "--trials" in options["study observability"]
    assert "--out" in options["study"] and "--trials" not in options["study"]


@pytest.fixture(scope="module")
def recording_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("options") / "rec.h5"
    assert main(["simulate", str(path), "--seconds", "4", "--seed", "2", "--epms", "2"]) == 0
    return path


def rows_per_block(csv_path, rate):
    t, position, _ = read_estimates_csv(csv_path)
    return np.round(np.diff(t) * rate).astype(int), position


def test_localize_block_lag_and_static(recording_path, tmp_path, rig):
    """--block sets the samples per estimate for every method; --static puts every batch block on one pose."""
    runs = {
        "smoother": ["localize", str(recording_path), "--method", "smoother", "--block", "10", "--lag", "1.5",
                     "--out", str(tmp_path / "smoother.csv"), "--quiet"],
        "ekf": ["localize", str(recording_path), "--method", "ekf", "--block", "10", "--out", str(tmp_path / "ekf.csv")],
        "batch": ["localize", str(recording_path), "--method", "batch", "--block", "25", "--static",
                  "--out", str(tmp_path / "batch.csv")],
    }
    for method, argv in runs.items():
        assert main(argv) in (0, 1), method  # 1: no estimate ok — still a run that wrote its CSV
    for method, block in (("smoother", 10), ("ekf", 10), ("batch", 25)):
        steps, position = rows_per_block(tmp_path / f"{method}.csv", rig.rate)
        assert len(steps) > 0 and np.all(steps == block), (method, steps)
    _, position = rows_per_block(tmp_path / "batch.csv", rig.rate)
    assert np.ptp(position, axis=0).max() < 1e-9  # one pose for the whole recording


def test_simulate_options_reach_the_recording(tmp_path, rig):
    drift = tmp_path / "drift.h5"
    assert main(["simulate", str(drift), "--epms", "1", "--seconds", "2", "--rate", "25", "--seed", "3",
                 "--motion", "drift", "--drift-speed", "2", "--drift-rate", "5", "--errors", "realistic",
                 "--position", "0.01", "-0.02", "0.03"]) == 0
    rec = read_recording(drift)
    assert rec.n_samples == 50 and rec.n_epms == 1 and rec.attrs["errors"] == "realistic" and rec.attrs["seed"] == 3
    np.testing.assert_allclose(np.diff(rec.t), 1 / 25)
    np.testing.assert_allclose(rec.truth_position[0], [0.01, -0.02, 0.03])
    elapsed = rec.t[-1] - rec.t[0]
    assert np.linalg.norm(rec.truth_position[-1] - rec.truth_position[0]) == pytest.approx(2e-3 * elapsed)
    turned = Rotation.from_quat(rec.truth_orientation[[0, -1]], scalar_first=True)
    assert (turned[0].inv() * turned[1]).magnitude() == pytest.approx(np.radians(5.0) * elapsed)

    spike = tmp_path / "spike.h5"
    assert main(["simulate", str(spike), "--seconds", "4", "--motion", "spike", "--spike-size", "10",
                 "--spike-duration", "1", "--position", "0", "0", "0"]) == 0
    rec = read_recording(spike)
    excursion = np.linalg.norm(rec.truth_position, axis=1)
    assert excursion.max() == pytest.approx(0.010, rel=1e-3)
    assert np.count_nonzero(excursion > 0) == pytest.approx(rec.n_samples / 4, abs=2)  # 1 s of 4

    move = tmp_path / "move.h5"
    assert main(["simulate", str(move), "--seconds", "20", "--motion", "move", "--speed", "5", "--turn", "30"]) == 0
    rec = read_recording(move)
    path = np.sum(np.linalg.norm(np.diff(rec.truth_position, axis=0), axis=1))
    assert path == pytest.approx(5e-3 * (rec.t[-1] - rec.t[0]), rel=0.02)
    np.testing.assert_allclose(np.linalg.norm(rec.gyro - rec.attrs["truth_gyro_bias"], axis=1), np.radians(30.0),
                               atol=5 * rig.imu.gyro_noise + rig.imu.gyro_lsb)  # the asked turn rate, read by the gyro


def test_calibrate_gravity_option_sets_the_fit_gravity(tmp_path, rng, rig):
    applied = 5e-3 * rng.normal(size=(40, 3)) / np.sqrt(3)
    reading = 1.01 * applied + 2e-5
    directions = np.vstack([np.eye(3), -np.eye(3), rng.normal(size=(10, 3))])
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    static = 9.80665 * directions + 0.02
    np.savetxt(tmp_path / "pairs.csv", np.hstack([applied, reading]), delimiter=",", fmt="%.17g",
               header=",".join(calibrate.MAG_COLUMNS), comments="")
    np.savetxt(tmp_path / "static.csv", static, delimiter=",", fmt="%.17g", header=",".join(calibrate.ACCEL_COLUMNS),
               comments="")
    assert main(["calibrate", "--mag-pairs", str(tmp_path / "pairs.csv"), "--accel-static", str(tmp_path / "static.csv"),
                 "--gravity", "9.80665", "--out", str(tmp_path / "cal.toml")]) == 0
    cal = load_calibration(tmp_path / "cal.toml")
    assert cal.accel.gravity_mps2 == 9.80665 != float(np.linalg.norm(rig.gravity_world))
    np.testing.assert_allclose(cal.accel.scale, 1.0, atol=1e-9)  # exact only with the |g| the readings were made at


STUDY_SIZES = [
    ["observability", "--out", "x", "--trials", "7", "--search", "9", "--seed", "5"],
    ["conditioning", "--out", "x", "--grid", "3", "--draws", "2"],
    ["observer", "--out", "x", "--poses", "3", "--budget", "100", "--smoother-poses", "1", "--smoother-lag", "1.5",
     "--errors", "realistic"],
    ["observer10k", "--out", "x", "--poses", "7", "--iterations", "9", "--chunk", "3", "--diagnostics", "0",
     "--errors", "none"],
    ["motion", "--out", "x", "--poses", "2", "--iterations", "5", "--motion-start", "1.5", "--smoother-poses", "0",
     "--smoother-lag", "2.5", "--errors", "realistic"],
    ["active", "--out", "x", "--poses", "4", "--iterations", "9", "--chunk", "2", "--smoother-poses", "1",
     "--smoother-blocks", "3", "--candidates", "16", "--errors", "none"],
]


@pytest.mark.parametrize("argv", STUDY_SIZES, ids=[a[0] for a in STUDY_SIZES])
@pytest.mark.parametrize("quick", [False, True])
def test_study_size_options_override_the_params(argv, quick):
    parser = argparse.ArgumentParser()
    study.configure(parser)
    args = parser.parse_args(argv + (["--quick"] if quick else []))
    module = study.STUDIES[argv[0]]
    params = study.params_for(module, args, load_rig())
    given = dict(zip(argv[1::2], argv[2::2]))
    for flag, text in given.items():
        if flag in study.SIZE_OPTIONS:
            field, kind, _ = study.SIZE_OPTIONS[flag]
            assert getattr(params, field) == kind(text), flag
    untouched = [f for f, (field, _, _) in study.SIZE_OPTIONS.items() if f not in given and hasattr(params, field)]
    base = module.QUICK if quick else module.Params()
    for flag in untouched:
        field = study.SIZE_OPTIONS[flag][0]
        assert getattr(params, field) == getattr(base, field), flag


def test_study_execution_options(tmp_path):
    parser = argparse.ArgumentParser()
    study.configure(parser)
    args = parser.parse_args(["observer", "--out", str(tmp_path), "--jobs", "3", "--backend", "dask",
                              "--address", "tcp://10.0.0.1:8786", "--no-cache", "--no-progress"])
    execution = study.execution_for(args, study.check_args(args))
    assert (execution.jobs, execution.backend, execution.address) == (3, "dask", "tcp://10.0.0.1:8786")
    assert execution.cache_dir is None and not execution.progress and not execution.fresh


def test_study_runs_with_a_fresh_sequential_cache(tmp_path, capsys):
    out = tmp_path / "conditioning"
    assert main(["study", "conditioning", "--quick", "--grid", "3", "--draws", "1", "--seed", "2",
                 "--backend", "sequential", "--jobs", "1", "--fresh", "--no-progress", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["params"]["grid"] == 3 and summary["params"]["seed"] == 2
    assert list((out / "cache").glob("*.npz"))  # --fresh recomputes and still writes the cache
    assert "wrote" in capsys.readouterr().out
