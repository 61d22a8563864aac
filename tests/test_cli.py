"""The command line end to end: simulate → info → localize, the CSV contract, clear errors."""

import csv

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
    assert error_mm < (0.5 if "static" in name else 6.0)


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
    assert main(["demo", "--seconds", "8", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for method in ("smoother", "batch", "ekf"):
        assert (tmp_path / f"estimate_{method}.csv").exists()
        assert f"{method} (" in out
