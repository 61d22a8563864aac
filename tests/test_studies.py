"""Paper studies: observability ranks, conditioning, the batched EKF and simulation against
their single-pose references, the chunk cache, and small end-to-end study runs."""

import argparse
import dataclasses
import json

import numpy as np
import pytest

from magfg.core.rig import load_rig
from magfg.estimators.ekf import PaperEKF
from magfg.sim.sensor_model import read_sensors
from magfg.sim.sensor_motion import MotionSpec, random_pose
from magfg.commands import study as study_command
from magfg.studies import conditioning, motion, observability, observer, observer10k
from magfg.studies.batched_sim import make_scenario
from magfg.studies.configurations import independent_configurations
from magfg.studies.parallel import Execution, run_chunks
from magfg.studies.report import comparison_table
from magfg.studies.runs import run_ekf, run_smoother, smoother_class

SEQUENTIAL = Execution(jobs=1, backend="sequential", progress=False)


def random_setups(rig, rng, m, n, count):
    poses = [random_pose(rig, rng) for _ in range(count)]
    draws = [independent_configurations(rig, m, n, rng) for _ in range(count)]
    return (np.array([r for r, _ in poses]), np.array([p for _, p in poses]),
            np.array([p for p, _ in draws]), np.array([a for _, a in draws]), np.full(m, rig.epm.moment))


@pytest.mark.parametrize("m", [1, 2, 4])
def test_rank_is_5_for_one_configuration_and_6_for_more(rig, m):
    rng = np.random.default_rng(2024 + m)
    for n, expected in ((1, 5), (2, 6), (3, 6), (10, 6)):
        J = observability.codistribution(rig, *random_setups(rig, rng, m, n, 30), whiten=True)
        assert J.shape == (30, 4 * n + 3, 6)
        ranks = observability.numerical_rank(np.linalg.svd(J, compute_uv=False))
        assert np.all(ranks == expected), (m, n, ranks)


def test_null_direction_for_one_configuration_is_rotation_about_gravity_with_the_predicted_shift(rig):
    """ξ = [α u_s, −α Rᵀ w] with w = ∇B⁻¹(B × u) nulls ∇_T O for n = 1 (module docstring)."""
    rotation, position, epm_position, epm_axis, moment = random_setups(rig, np.random.default_rng(7), 2, 1, 20)
    J = observability.codistribution(rig, rotation, position, epm_position, epm_axis, moment)
    w = observability.null_shift(rig, position, epm_position, epm_axis, moment)[:, 0]  # (20, 3) world, m/rad
    up_sensor = np.einsum("pji,j->pi", rotation, rig.up_world)
    xi = np.concatenate([up_sensor, -np.einsum("pji,pj->pi", rotation, w)], axis=-1)
    residual = np.linalg.norm(np.einsum("prk,pk->pr", J, xi), axis=-1)
    scale = np.linalg.norm(J, axis=(-2, -1)) * np.linalg.norm(xi, axis=-1)
    assert np.all(residual < 1e-9 * scale)


def test_constructed_degenerate_pairs_lose_rank_and_the_control_does_not(rig):
    cases = observability.degenerate_cases(rig, 12, np.random.default_rng(3))
    for name in ("repeated configuration", "all moments reversed", "fields parallel to gravity"):
        assert cases[name]["rank_counts"] == {5: 12}, name
    assert cases["one of two moments reversed (control)"]["rank_counts"] == {6: 12}


def test_condition_numbers_are_finite_and_one_epm_is_worse_than_two(rig):
    points = np.concatenate([conditioning.plane_points(rig, plane, 5) for plane in conditioning.PLANES])
    medians = {}
    for m in (1, 2):
        values = []
        for draw in range(5):
            epm_position, epm_axis = independent_configurations(rig, m, 20, np.random.default_rng([0, m, draw]))
            values.append(conditioning.condition_numbers(rig, points, epm_position, epm_axis,
                                                         np.full(m, rig.epm.moment), (2, 20)))
        values = np.array(values)  # (draws, scalings, n, points)
        assert np.all(np.isfinite(values)) and np.all(values >= 1.0)
        medians[m] = np.median(values[:, 0], axis=(0, -1))  # whitened, per n
    assert np.all(medians[1] > 1.2 * medians[2]), medians


def test_raw_condition_number_does_not_depend_on_the_sensor_orientation(rig):
    rng = np.random.default_rng(11)
    _, position, epm_position, epm_axis, moment = random_setups(rig, rng, 2, 5, 8)
    rotation = np.array([random_pose(rig, rng)[0] for _ in range(8)])
    spectra = [np.linalg.svd(observability.codistribution(rig, R, position, epm_position, epm_axis, moment),
                             compute_uv=False) for R in (np.broadcast_to(np.eye(3), rotation.shape), rotation)]
    np.testing.assert_allclose(spectra[0], spectra[1], rtol=1e-9)


@pytest.mark.parametrize("motion", [None, MotionSpec(kind="drift", linear_velocity=1e-3, angular_velocity=0.3)])
@pytest.mark.parametrize("errors", ["none", "realistic"])
def test_batched_simulation_matches_read_sensors_pose_by_pose(rig, motion, errors):
    scenario = make_scenario(rig, 3, 5, 4, 7, seed=3, motion=motion, errors=errors)
    P, n, m = 7, 5, 3
    batched_rng, reference_rng = np.random.default_rng(1), np.random.default_rng(1)
    for k in range(scenario.n_blocks):
        batched = scenario.block_readings(rig, k, batched_rng)
        s = scenario.block_slice(k)
        R = scenario.rotation[:, None] if scenario.static else scenario.rotation[:, s]
        p = scenario.position[:, None] if scenario.static else scenario.position[:, s]
        reference = read_sensors(
            rig, np.broadcast_to(R, (P, n, 3, 3)).reshape(-1, 3, 3), np.broadcast_to(p, (P, n, 3)).reshape(-1, 3),
            np.broadcast_to(scenario.epm_position[s], (P, n, m, 3)).reshape(-1, m, 3),
            np.broadcast_to(scenario.epm_axis[s], (P, n, m, 3)).reshape(-1, m, 3),
            scenario.epm_moment, scenario.errors, reference_rng)
        for key, value in reference.items():
            # Readings are quantized: a different last bit in the field may move one LSB, never more.
            lsb = rig.magnetometer.lsb if key == "mag" else rig.imu.accel_lsb
            np.testing.assert_allclose(batched[key].reshape(value.shape), value, rtol=0, atol=1.01 * lsb, err_msg=key)
            assert np.mean(batched[key].reshape(value.shape) == value) > 0.999, key


def test_batched_ekf_run_equals_paper_ekf_step_for_step(rig):
    scenario = make_scenario(rig, 2, rig.block, 5, 3, seed=21)
    _, rotation, position = run_ekf(rig, scenario, keep_estimates=True)
    for pose in range(scenario.n_poses):
        ekf = PaperEKF(rig, scenario.epm_moment)
        estimates = [e for e in (ekf.push(s) for s in scenario.samples(rig, pose)) if e is not None]
        assert len(estimates) == scenario.n_blocks
        for k, estimate in enumerate(estimates):
            np.testing.assert_allclose(estimate.rotation, rotation[pose, k], rtol=0, atol=1e-12)
            np.testing.assert_allclose(estimate.position, position[pose, k], rtol=0, atol=1e-12)


def test_dropping_diverged_filters_changes_nothing(rig):
    scenario = make_scenario(rig, 2, rig.block, 40, 30, seed=5)
    dropped, kept = run_ekf(rig, scenario, drop_diverged=True), run_ekf(rig, scenario, drop_diverged=False)
    assert dropped.diverged.any(), "the check needs at least one diverging pose; pick another seed"
    for name in ("position_error", "trace_error", "position_ok", "rotation_ok", "diverged"):
        np.testing.assert_array_equal(getattr(dropped, name), getattr(kept, name), err_msg=name)


def _count_call(counter, x):
    counter.write_text(counter.read_text() + "x")
    return x * x


def test_run_chunks_caches_results_and_recomputes_only_when_fresh(tmp_path):
    counter = tmp_path / "calls"
    counter.write_text("")
    tasks = [dict(counter=counter, x=x) for x in range(4)]
    execution = dataclasses.replace(SEQUENTIAL, cache_dir=tmp_path / "cache")
    assert run_chunks(_count_call, tasks, execution, desc="test") == [0, 1, 4, 9]
    assert run_chunks(_count_call, tasks, execution, desc="test") == [0, 1, 4, 9]
    assert len(counter.read_text()) == 4
    run_chunks(_count_call, tasks[:2], dataclasses.replace(execution, fresh=True), desc="test")
    assert len(counter.read_text()) == 6


def test_execution_rejects_unknown_backend():
    with pytest.raises(ValueError, match="unknown backend"):
        Execution(backend="spark")


def test_small_observer_sweep_writes_a_sane_summary(rig, tmp_path):
    params = observer.Params(poses=8, m_values=(1, 2), n_values=(5, 20), budget=100, smoother_poses=1,
                             smoother_budget=20)
    summary = observer.run(params, tmp_path, SEQUENTIAL)
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["study"] == "observer" and written["seconds"] > 0
    for m in (1, 2):
        for n in (5, 20):
            fraction = written["ekf"]["converged_fraction"][f"m={m}"][f"n={n}"]
            assert 0.0 <= fraction <= 1.0
            mean = written["ekf"]["mean_configurations"][f"m={m}"][f"n={n}"]
            assert (mean is None) == (fraction == 0.0)
            if mean is not None:
                assert n <= mean <= n * (observer.blocks_for(100, n) - 150 + 1)
    assert written["blocks_per_n"] == {"n=5": 170, "n=20": 155}
    assert isinstance(summary["smoother"], dict) == (smoother_class() is not None)
    assert (tmp_path / "observer.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| Claim | Paper | magfg | Agrees? |" in (tmp_path / "report.md").read_text()


def test_small_conditioning_study_checks_the_papers_claims(tmp_path):
    summary = conditioning.run(conditioning.QUICK, tmp_path, SEQUENTIAL)
    assert summary["all_finite"]
    for model in ("path", "independent"):
        for scaling in conditioning.SCALINGS:
            claims = summary["claims"][model][scaling]
            assert set(claims) == {"m1_over_m2", "n20_over_nmax"}  # QUICK has m = 1, 2 only
            assert all(isinstance(c["holds"], bool) for c in claims.values())
    assert {"conditioning_maps.png", "conditioning_vs_n.png", "summary.json", "report.md"} <= {
        p.name for p in tmp_path.iterdir()}


@pytest.mark.parametrize("paths", ["smooth", "independent"])
def test_small_observer10k_reports_the_headline_fractions_on_both_path_models(rig, tmp_path, paths):
    params = observer10k.Params(poses=24, iterations=160, chunk=12, diagnostics=12, paths=paths)
    summary = observer10k.run(params, tmp_path, SEQUENTIAL)
    assert summary["poses"] == 24 and summary["seconds"] > 0 and summary["paths"] == paths
    for key in ("converged_fraction", "below_1mm_fraction", "diverged_fraction", "orientation_converged_fraction"):
        assert 0.0 <= summary[key] <= 1.0, key
    assert summary["latest_detectable_step"] == 11
    assert set(summary["diagnostics"]) >= {"converged_by_start_angle", *observer10k.variants(paths)}
    other = observer10k.other_paths(paths)
    assert summary["by_paths"][paths]["poses"] == 24 and summary["by_paths"][other]["poses"] == 12
    assert summary["by_paths"][paths]["converged_fraction"] == summary["converged_fraction"]
    # The other model's run is the diagnostic variant of that name, on the first 12 poses.
    assert summary["by_paths"][other]["converged_fraction"] == summary["diagnostics"][observer10k.PATH_LABELS[other]]
    table = comparison_table(tmp_path / "report.md")
    for label in observer10k.PATH_LABELS.values():
        assert sum(f"; {label}," in row for row in table.splitlines()) == 3, label
    assert {"observer10k.png", "observer10k_why.png"} <= {p.name for p in tmp_path.iterdir()}


def test_independent_paths_draw_each_configuration_afresh_and_unknown_paths_are_refused(rig):
    smooth = make_scenario(rig, 2, rig.block, 2, 3, seed=4)
    independent = make_scenario(rig, 2, rig.block, 2, 3, seed=4, paths="independent")
    np.testing.assert_array_equal(smooth.rotation, independent.rotation)  # same poses, other EPM configurations
    step = rig.epm.motion.max_speed / rig.rate  # m: the most a smooth path's EPM moves between samples
    assert np.linalg.norm(np.diff(smooth.epm_position, axis=0), axis=-1).max() <= step * (1 + 1e-9)
    assert np.median(np.linalg.norm(np.diff(independent.epm_position, axis=0), axis=-1)) > 10 * step
    with pytest.raises(ValueError, match="unknown EPM paths 'straight'"):
        make_scenario(rig, 2, rig.block, 2, 3, seed=4, paths="straight")
    with pytest.raises(ValueError, match="unknown EPM paths"):
        observer.run(dataclasses.replace(observer.QUICK, paths="straight"), "unused", SEQUENTIAL)


def test_small_motion_study_compares_with_its_static_baseline(rig, tmp_path):
    params = dataclasses.replace(motion.QUICK, poses=6, smoother_poses=0)
    summary = motion.run(params, tmp_path, SEQUENTIAL)
    effects = summary["effects"]["ekf"]
    static = effects[0]
    assert static["family"] == "static" and static["settled_fraction"] > 0
    assert static["kept_fraction"] == 1.0 and static["harmless"]
    assert all(0.0 <= e["kept_fraction"] <= 1.0 for e in effects)
    assert [e["family"] for e in effects[1:]] == ["linear", "linear", "angular", "spike 50 mm"]
    assert summary["smoother"].startswith(("disabled", "not available"))
    with pytest.raises(ValueError, match="settling window"):
        motion.run(dataclasses.replace(params, motion_start=60.0), tmp_path, SEQUENTIAL)


@pytest.mark.skipif(smoother_class() is None, reason="magfg.estimators.smoother not importable")
def test_smoother_run_scores_one_step_per_block(rig):
    scenario = make_scenario(rig, 2, rig.block, 6, 2, seed=4)
    traces = run_smoother(rig, scenario, 1)
    assert traces.position_error.shape == (1, 6)
    assert traces.position_error[0, -1] < 5e-3  # a static pose, noise only: the smoother has it by now


def test_study_command_runs_observability_and_checks_its_options(tmp_path):
    parser = argparse.ArgumentParser()
    study_command.configure(parser)
    args = parser.parse_args(["observability", "--quick", "--out", str(tmp_path), "--jobs", "2", "--no-progress"])
    assert study_command.run(args) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["rank_by_n"] == {"1": 5, "2": 6, "5": 6}
    with pytest.raises(ValueError, match="unknown error budget"):
        study_command.params_for(observer, parser.parse_args(["observer", "--out", "x", "--errors", "bogus"]), load_rig())
    overridden = study_command.params_for(observer10k, parser.parse_args(["observer10k", "--out", "x", "--poses", "7"]), load_rig())
    assert overridden.poses == 7 and overridden.iterations == observer10k.Params().iterations
    for module, argv in ((observer, ["observer", "--out", "x", "--paths", "independent"]),
                         (observer10k, ["observer10k", "--out", "x", "--paths", "independent"]),
                         (motion, ["motion", "--out", "x", "--paths", "independent"])):
        assert study_command.params_for(module, parser.parse_args(argv), load_rig()).paths == "independent"
        assert study_command.params_for(module, parser.parse_args(argv[:3]), load_rig()).paths == "smooth"
    with pytest.raises(SystemExit):
        parser.parse_args(["observer", "--out", "x", "--paths", "straight"])
