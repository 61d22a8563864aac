"""magfg plot and localize --plot: every figure renders (PNG and SVG in the test's output folder) and its
axes carry the data they claim: errors against truth with ±3σ bands, 3D paths, field, quality flags;
a recording without truth still gets its path, field and quality figures."""

from dataclasses import replace

import numpy as np
import pytest
from matplotlib.image import imread

from magfg.cli import main
from magfg.core.evaluation import truth_at
from magfg.io.recording import read_recording, write_recording
from magfg.plots.render import run_figures
from magfg.plots.runs import read_run


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plots")
    rec = folder / "rec.h5"
    assert main(["simulate", str(rec), "--seconds", "4", "--seed", "8", "--epms", "2"]) == 0
    assert main(["localize", str(rec), "--method", "smoother", "--out", str(folder / "smoother.csv"), "--quiet",
                 "--plot", str(folder / "one_step")]) == 0
    assert main(["localize", str(rec), "--method", "batch", "--static", "--out", str(folder / "batch.csv")]) == 0
    return folder, read_recording(rec), [read_run(folder / "smoother.csv"), read_run(folder / "batch.csv")]


def lines_by_label(ax):
    return {line.get_label(): line for line in ax.get_lines()}


def test_error_figures_show_each_runs_ok_errors_inside_their_axes(session, rig):
    _, recording, runs = session
    figures, skipped = run_figures(recording, runs, rig)
    assert not skipped
    for name, scale, unit in (("position_error", 1e3, "mm"), ("orientation_error", np.degrees(1.0), "deg")):
        axes = figures[name].axes
        assert len(axes) == 3
        for run in runs:
            ok = run.ok
            R_true, p_true = truth_at(recording, run.t[ok])
            if name == "position_error":
                expected = scale * (run.position[ok] - p_true)
            else:
                from scipy.spatial.transform import Rotation
                expected = scale * (Rotation.from_matrix(np.swapaxes(run.rotation[ok], 1, 2) @ R_true).as_rotvec())
            for i, ax in enumerate(axes):
                line = lines_by_label(ax)[run.label]
                np.testing.assert_allclose(line.get_xdata(), run.t[ok])
                np.testing.assert_allclose(line.get_ydata(), expected[:, i], atol=1e-9)
                low, high = ax.get_ylim()
                assert low <= expected[:, i].min() and expected[:, i].max() <= high
                assert unit in ax.get_ylabel()
        band = [c for c in axes[0].collections if c.get_label() == f"{runs[0].label} ±3σ"][0]
        extent = np.abs(band.get_paths()[0].vertices[:, 1]).max()
        sigma_index = 3 if name == "position_error" else 0
        ok = runs[0].ok
        if name == "position_error":
            world = runs[0].rotation @ runs[0].covariance[:, 3:, 3:] @ np.swapaxes(runs[0].rotation, 1, 2)
            sigma = np.sqrt(world[ok, 0, 0])
        else:
            sigma = np.sqrt(runs[0].covariance[ok, sigma_index, sigma_index])
        assert extent == pytest.approx(3.0 * scale * sigma.max(), rel=1e-9)


def test_path_field_and_quality_figures_carry_the_recording(session, rig):
    _, recording, runs = session
    figures, _ = run_figures(recording, runs, rig)
    (ax,) = figures["path"].axes
    lows = [ax.get_xlim3d()[0], ax.get_ylim3d()[0], ax.get_zlim3d()[0]]
    highs = [ax.get_xlim3d()[1], ax.get_ylim3d()[1], ax.get_zlim3d()[1]]
    epm_mm = 1e3 * recording.epm_position.reshape(-1, 3)
    half_mm = 1e3 * rig.workspace_side / 2.0
    assert np.all(lows <= np.minimum(epm_mm.min(0), -half_mm)) and np.all(highs >= np.maximum(epm_mm.max(0), half_mm))
    truth = lines_by_label(ax)["truth"]
    np.testing.assert_allclose(np.asarray(truth.get_data_3d()).T, 1e3 * recording.truth_position)
    field_ax, flag_ax = figures["field"].axes
    magnitude = lines_by_label(field_ax)["|B|"].get_ydata()
    np.testing.assert_allclose(magnitude, 1e3 * np.linalg.norm(recording.mag, axis=1))
    assert field_ax.get_ylim()[1] >= max(magnitude.max(), 1e3 * rig.magnetometer.range)
    assert "field saturated (0)" in [t.get_text() for t in flag_ax.get_legend().get_texts()]
    (quality_ax,) = figures["quality"].axes
    points = sum(len(c.get_offsets()) for c in quality_ax.collections)
    assert points == sum(len(run.t) for run in runs)


def test_localize_plot_writes_every_figure_as_png_and_svg(session):
    folder, _, _ = session
    written = sorted((folder / "one_step").iterdir())  # localize --plot, in the fixture
    names = ("path", "field", "quality", "position_error", "orientation_error")
    assert {p.name for p in written} == {f"{n}.{s}" for n in names for s in ("png", "svg")}
    for path in written:
        if path.suffix == ".png":
            height, width = imread(path).shape[:2]
            assert height > 300 and width > 500
        else:
            assert path.read_text().lstrip().startswith("<?xml")


def test_a_recording_without_truth_still_gets_path_field_and_quality(session, tmp_path, capsys, rig):
    folder, recording, runs = session
    bare = replace(recording, truth_position=None, truth_orientation=None)
    figures, skipped = run_figures(bare, runs, rig)
    assert set(figures) == {"path", "field", "quality"}
    assert "truth" not in lines_by_label(figures["path"].axes[0])
    assert dict(skipped) == {"position_error": "the recording has no truth", "orientation_error": "the recording has no truth"}
    write_recording(tmp_path / "bare.h5", bare)
    assert main(["plot", str(tmp_path / "bare.h5"), str(folder / "smoother.csv"), str(folder / "batch.csv"),
                 "--out", str(tmp_path / "figs"), "--rig", str(folder.parent / "none.toml")]) == 2
    assert "none.toml" in capsys.readouterr().err
    assert main(["plot", str(tmp_path / "bare.h5"), "--out", str(tmp_path / "alone")]) == 0  # no estimate file either
    printed = capsys.readouterr().out
    assert "not drawn: position_error (the recording has no truth)" in printed and "not drawn: quality" in printed
    assert {p.name for p in (tmp_path / "alone").iterdir()} == {f"{n}.{s}" for n in ("path", "field")
                                                                for s in ("png", "svg")}
