"""--rig RIG.toml, the truth's field model, --rig-seed and pose tours, through the commands."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factors import field_in_sensor
from magfg.cli import main
from magfg.core.rig import RigFileError, load_rig, rig_file
from magfg.io.recording import read_recording


def write_rig(path, **replacements):
    """A copy of the shipped rig file with some lines replaced (old line text -> new)."""
    text = rig_file().read_text()
    for old, new in replacements.items():
        assert old in text, old
        text = text.replace(old, new)
    path.write_text(text)
    return path


@pytest.fixture
def dipole_rig(tmp_path):
    return write_rig(tmp_path / "dipole.toml", **{'field_model = "cylinder"': 'field_model = "dipole"',
                                                  "moment = 970.1 ": "moment = 800.0 "})


def truth_field_sensor(recording, field_model):
    R = Rotation.from_quat(recording.truth_orientation, scalar_first=True).as_matrix()
    return field_in_sensor(R, recording.truth_position, recording.epm_position, recording.epm_axis,
                           recording.epm_moment, field_model)[0]


def test_rig_file_sets_what_simulate_and_localize_use(tmp_path, dipole_rig, capsys):
    out = tmp_path / "rec.h5"
    assert main(["simulate", str(out), "--seconds", "4", "--seed", "3", "--rig", str(dipole_rig)]) == 0
    recording = read_recording(out)
    assert recording.attrs["field_model"] == "dipole"
    np.testing.assert_array_equal(recording.epm_moment, [800.0, 800.0])
    rig = load_rig(dipole_rig)
    residual = recording.mag - truth_field_sensor(recording, rig.field_model)
    assert np.std(residual) < 2 * rig.magnetometer.noise  # noise only: the truth is the rig file's dipole
    capsys.readouterr()
    assert main(["localize", str(out), "--method", "batch", "--static", "--quiet", "--rig", str(dipole_rig)]) == 0
    error_mm = float(capsys.readouterr().out.split("final position error")[1].split("mm")[0])
    assert error_mm < 0.3


def test_study_takes_the_rig_file(tmp_path, dipole_rig):
    assert main(["study", "observability", "--quick", "--no-progress", "--jobs", "1", "--out", str(tmp_path / "s"),
                 "--rig", str(dipole_rig)]) == 0
    assert (tmp_path / "s" / "report.md").exists()


@pytest.mark.parametrize("content, words", [
    (None, "cannot read"),
    ("[epm\n", "not valid TOML"),
    ('[workspace]\nside = 0.2\n', "missing entry"),
])
def test_a_bad_rig_file_is_named_with_its_problem(tmp_path, capsys, content, words):
    path = tmp_path / "bad.toml"
    if content is not None:
        path.write_text(content)
    assert main(["simulate", str(tmp_path / "x.h5"), "--rig", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and words in err and "Traceback" not in err


def test_an_unknown_field_model_in_the_rig_file_is_refused(tmp_path):
    path = write_rig(tmp_path / "rig.toml", **{'field_model = "cylinder"': 'field_model = "sphere"'})
    with pytest.raises(RigFileError, match="field_model = 'sphere'"):
        load_rig(path)


@pytest.mark.parametrize("model", ["cylinder", "dipole"])
def test_the_truth_uses_the_field_model_asked_for(tmp_path, rig, model):
    out = tmp_path / "rec.h5"
    assert main(["simulate", str(out), "--seconds", "2", "--field-model", model]) == 0
    recording = read_recording(out)
    assert recording.attrs["field_model"] == model
    own = recording.mag - truth_field_sensor(recording, rig.with_field_model(model).field_model)
    other = "dipole" if model == "cylinder" else "cylinder"
    theirs = recording.mag - truth_field_sensor(recording, rig.with_field_model(other).field_model)
    assert np.std(own) < 2 * rig.magnetometer.noise
    assert np.std(theirs) > 5 * rig.magnetometer.noise  # the models differ by far more than the noise here


def test_the_rig_seed_alone_draws_the_rig_errors(tmp_path):
    paths = {}
    for name, seed, rig_seed in [("a", 1, 5), ("b", 2, 5), ("c", 1, 6)]:
        paths[name] = tmp_path / f"{name}.h5"
        assert main(["simulate", str(paths[name]), "--seconds", "1", "--seed", str(seed), "--errors", "realistic",
                     "--rig-seed", str(rig_seed)]) == 0
    a, b, c = (read_recording(paths[k]) for k in "abc")
    assert not np.allclose(a.epm_position, b.epm_position)  # different runs ...
    np.testing.assert_array_equal(a.truth_rig.hall_offset, b.truth_rig.hall_offset)  # ... of one physical rig
    np.testing.assert_array_equal(a.truth_rig.epm_position, b.truth_rig.epm_position)
    assert not np.allclose(a.truth_rig.epm_position, c.truth_rig.epm_position)
    assert a.attrs["rig_seed"] == 5


def test_a_pose_tour_visits_k_static_poses_for_equal_times(tmp_path, rig):
    out = tmp_path / "tour.h5"
    assert main(["simulate", str(out), "--seconds", "8", "--motion", "poses", "--poses", "4"]) == 0
    recording = read_recording(out)
    moves = np.flatnonzero(np.any(np.diff(recording.truth_position, axis=0) != 0, axis=1)) + 1
    np.testing.assert_array_equal(moves, [100, 200, 300])
    half = rig.workspace_side / 2
    assert np.all(np.abs(recording.truth_position) <= half)
    with pytest.raises(SystemExit):
        main(["simulate", str(out), "--motion", "poses", "--poses", "0"])
