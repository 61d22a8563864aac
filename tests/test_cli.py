"""The command line end to end: simulate → info → localize, the CSV contract, clear errors."""

import ast
import csv
import os
import shutil
import signal
import subprocess
import sys

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from magfg.cli import main
from magfg.io.estimates import CSV_HEADER, read_estimates_csv
from magfg.io.recording import read_recording
from magfg.core.rig import rig_file


def test_simulate_info_localize_round_trip(tmp_path, capsys):
    recording_path = tmp_path / "rec.h5"
    assert main(["simulate", str(recording_path), "--epms", "3", "--seconds", "4", "--seed", "2"]) == 0
    recording = read_recording(recording_path)
    assert recording.n_epms == 3 and recording.n_samples == 200
    assert main(["info", str(recording_path)]) == 0
    info = capsys.readouterr().out
    assert "200 samples" in info and "3 EPM(s)" in info and "truth present" in info
    for method in ("smoother", "batch", "ekf"):
        csv_path = tmp_path / f"{method}.csv"
        # The paper's EKF from T0 = I has not converged after 4 s here: every estimate is poor_fit, exit 1.
        expected = 1 if method == "ekf" else 0
        assert main(["localize", str(recording_path), "--method", method, "--out", str(csv_path), "--quiet"]) == expected
        out = capsys.readouterr().out
        assert ("final position error" in out) == (method != "ekf")
        with open(csv_path) as f:
            header = next(csv.reader(f))
        assert header[:8] == CSV_HEADER
        t, position, quaternion = read_estimates_csv(csv_path)
        np.testing.assert_allclose(np.linalg.norm(quaternion, axis=1), 1.0, atol=1e-6)
        assert np.all(np.isin(t, recording.t))  # each row's t is the time of a sample used
        if method != "ekf":  # the factor graph must be right on this recording; the EKF may not be
            R_true = Rotation.from_quat(recording.truth_orientation[0], scalar_first=True)
            R_est = Rotation.from_quat(quaternion[-1], scalar_first=True)
            assert np.linalg.norm(position[-1] - recording.truth_position[0]) < 1e-3
            assert (R_true.inv() * R_est).magnitude() < np.radians(0.5)


@pytest.mark.parametrize("name", ["sample_static_m2.h5", "sample_drift_m2_realistic.h5"])
def test_shipped_sample_recordings_load_and_localize(name, capsys):
    path = rig_file().parent / name
    assert main(["localize", str(path), "--quiet"]) == 0
    out = capsys.readouterr().out
    error_mm = float(out.split("final position error")[1].split("mm")[0])
    # The rig file assumes the realistic error budget and the smoother estimates those errors
    # (magfg.estimators.rig_state): on the error-free static sample it ends within their σ
    # (0.3-0.4 mm per axis), on the drifting realistic one within the rig-fidelity targets.
    assert error_mm < (1.0 if "static" in name else 2.0)


def test_bad_input_is_a_clear_error_not_a_traceback(tmp_path, capsys):
    junk = tmp_path / "junk.h5"
    junk.write_text("nope")
    assert main(["localize", str(junk)]) == 2
    assert "not a readable HDF5 file" in capsys.readouterr().err
    assert main(["simulate", str(tmp_path / "x.h5"), "--epms", "9"]) == 2
    assert "1..6 EPMs" in capsys.readouterr().err
    assert main(["localize", str(tmp_path / "absent.h5")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_demo_runs_all_three_methods(tmp_path, capsys):
    assert main(["demo", "--seconds", "8", "--seed", "9", "--out", str(tmp_path)]) == 0
    assert read_recording(tmp_path / "demo.h5").attrs["seed"] == 9  # not the default (4)
    out = capsys.readouterr().out
    for method in ("smoother", "batch", "ekf"):
        assert (tmp_path / f"estimate_{method}.csv").exists()
        assert f"{method} (" in out


@pytest.fixture(scope="module")
def recording_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "rec.h5"
    assert main(["simulate", str(path), "--seconds", "3", "--seed", "6"]) == 0
    return path


def magfg_subprocess(*argv, stdout=subprocess.PIPE, code=None):
    """Run ``python -m magfg.cli argv`` (or ``code`` with argv) in a fresh interpreter."""
    command = [sys.executable, "-m", "magfg.cli", *argv] if code is None else [sys.executable, "-c", code, *argv]
    return subprocess.run(command, stdout=stdout, stderr=subprocess.PIPE, text=True, timeout=120)


HEAVY = ("gtsam", "matplotlib", "scipy", "magfg.estimators", "magfg.studies", "magfg.live", "magfg.sim")
LOADED_AFTER = f"""
import sys
from magfg.cli import main
try:
    main(sys.argv[1:])
except SystemExit:
    pass
print(sorted({{m.split(".")[0] if not m.startswith("magfg.") else ".".join(m.split(".")[:2]) for m in sys.modules}}))
"""


@pytest.mark.parametrize("argv", [["--help"], ["info", "REC"]])
def test_help_and_info_load_no_heavy_module(argv, recording_file):
    """Start-up stays fast by design: neither loads gtsam, matplotlib, scipy nor any estimator or study."""
    argv = [str(recording_file) if a == "REC" else a for a in argv]
    result = magfg_subprocess(*argv, code=LOADED_AFTER)
    loaded = set(ast.literal_eval(result.stdout.strip().splitlines()[-1]))
    assert not loaded & set(HEAVY), loaded & set(HEAVY)
    assert "magfg.commands" in loaded if argv[0] == "info" else "magfg.commands" not in loaded


@pytest.mark.parametrize("argv, status", [
    (["info", "REC"], 128 + signal.SIGPIPE),  # as for `cat`, which SIGPIPE ends
    (["--help"], 0),  # argparse drops a failed help write and exits 0, as it does everywhere
    (["simulate", "--help"], 0),
])
def test_a_closed_stdout_pipe_ends_quietly(argv, status, recording_file):
    """`magfg ... | head -1` when head has gone: no traceback, no error line, a conventional status."""
    argv = [str(recording_file) if a == "REC" else a for a in argv]
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader is gone before magfg writes a byte
    try:
        result = magfg_subprocess(*argv, stdout=write_end)
    finally:
        os.close(write_end)
    assert result.stderr == ""
    assert result.returncode == status


def test_version_attribute_that_is_an_array_is_a_clear_error(recording_file, tmp_path, capsys):
    path = tmp_path / "v.h5"
    shutil.copy(recording_file, path)
    with h5py.File(path, "a") as f:
        f.attrs["version"] = [1, 1]
    assert main(["info", str(path)]) == 2
    assert "attribute 'version' is an array of shape (2,)" in capsys.readouterr().err


def test_block_must_be_at_least_one(recording_file, capsys):
    for method in ("batch", "smoother", "ekf"):
        with pytest.raises(SystemExit) as stop:
            main(["localize", str(recording_file), "--method", method, "--block", "0"])
        assert stop.value.code == 2
        assert "argument --block: invalid positive integer value: '0'" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["localize", "REC", "--method", "batch", "--lag", "1"], "--lag applies to --method smoother only, not batch"),
    (["localize", "REC", "--method", "ekf", "--lag", "1"], "--lag applies to --method smoother only, not ekf"),
    (["localize", "REC", "--method", "smoother", "--static"], "--static applies to --method batch only, not smoother"),
    (["localize", "REC", "--method", "ekf", "--static"], "--static applies to --method batch only, not ekf"),
    (["localize", "REC", "--static"], "--static applies to --method batch only, not smoother"),  # the default method
    (["simulate", "OUT", "--drift-speed", "1"], "--drift-speed applies to --motion drift only, not static"),
    (["simulate", "OUT", "--motion", "spike", "--drift-rate", "1"], "--drift-rate applies to --motion drift only, not spike"),
    (["simulate", "OUT", "--motion", "drift", "--spike-size", "5"], "--spike-size applies to --motion spike only, not drift"),
    (["simulate", "OUT", "--spike-duration", "1"], "--spike-duration applies to --motion spike only, not static"),
    (["study", "observability", "--out", "OUT", "--address", "x:1"], "--address applies to --backend dask or ray only"),
    (["study", "observability", "--out", "OUT", "--fresh", "--no-cache"], "--fresh recomputes cached chunks"),
])
def test_options_that_do_not_apply_are_errors(argv, message, recording_file, tmp_path, capsys):
    argv = [str(recording_file) if a == "REC" else str(tmp_path / "out") if a == "OUT" else a for a in argv]
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_out_may_not_overwrite_the_recording(recording_file, tmp_path, capsys):
    before = recording_file.read_bytes()
    link = tmp_path / "hard.h5"
    os.link(recording_file, link)
    relative = os.path.relpath(recording_file)
    for out in (str(recording_file), relative, str(link)):
        assert main(["localize", str(recording_file), "--out", out, "--quiet"]) == 2
        assert "is also an input" in capsys.readouterr().err
    assert recording_file.read_bytes() == before


def test_out_may_not_overwrite_a_calibration_input(tmp_path, capsys):
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("bx_applied_T\n")
    assert main(["calibrate", "--mag-pairs", str(pairs), "--accel-static", str(tmp_path / "s.csv"),
                 "--out", str(pairs)]) == 2
    assert "is also an input" in capsys.readouterr().err
    assert pairs.read_text() == "bx_applied_T\n"


@pytest.mark.parametrize("argv, message", [
    (["localize", "REC", "--out", ""], "--out is empty"),
    (["localize", "REC", "--out", " "], "--out is empty"),
    (["simulate", ""], "out is empty"),
    (["calibrate", "--mag-pairs", "a.csv", "--accel-static", "b.csv", "--out", ""], "--out is empty"),
    (["demo", "--out", ""], "--out is empty"),
    (["study", "observability", "--out", ""], "--out is empty"),
    (["localize", "REC", "--out", "/no/such/folder/est.csv"], "folder /no/such/folder does not exist"),
    (["localize", "REC", "--out", "TMP"], "is a folder; name a file"),
])
def test_out_must_name_a_usable_path(argv, message, recording_file, tmp_path, capsys):
    argv = [str(recording_file) if a == "REC" else str(tmp_path) if a == "TMP" else a for a in argv]
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_estimate_csv_with_a_byte_order_mark_reads_the_same(recording_file, tmp_path):
    """Spreadsheet tools save UTF-8 with a BOM; the first column is still 't', not '\\ufefft'."""
    plain = tmp_path / "est.csv"
    assert main(["localize", str(recording_file), "--method", "ekf", "--out", str(plain), "--quiet"]) in (0, 1)
    marked = tmp_path / "bom.csv"
    marked.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())
    for a, b in zip(read_estimates_csv(plain, with_quality=True), read_estimates_csv(marked, with_quality=True)):
        np.testing.assert_array_equal(a, b)
    assert len(read_estimates_csv(marked)[0]) > 0
