"""Active sensing in the loop: magfg simulate --epm-paths planned, magfg live --emulate --plan, magfg study active."""

import argparse
import json
import socket

import numpy as np

from magfg.cli import main
from magfg.commands import live
from magfg.emulation import SimClock
from magfg.io.recording import read_recording
from magfg.live.pose_stream import parse_pose_line
from magfg.planning.arms import ArmLimits
from magfg.studies import active
from magfg.studies.parallel import Execution


def test_planned_recording_follows_the_arm_limits_and_moves(rig, tmp_path, capsys):
    out = tmp_path / "planned.h5"
    assert main(["simulate", str(out), "--epm-paths", "planned", "--seconds", "2.9", "--seed", "4"]) == 0
    recording = read_recording(out)
    assert recording.n_samples == 145 and recording.attrs["epm_paths"] == "planned"
    limits = ArmLimits.from_rig(rig, 2)
    uv = limits.plane_coordinates(recording.epm_position)
    assert np.allclose(limits.world(uv), recording.epm_position) and np.abs(uv).max() <= limits.half_side
    speed = np.linalg.norm(np.diff(uv, axis=0), axis=-1) * rig.rate
    assert speed.max() <= limits.max_speed * (1 + 1e-9)
    assert speed[20:].mean() > 0.2 * limits.max_speed  # the planner moves the arms


def test_planned_paths_refuse_what_they_cannot_do(rig, tmp_path, capsys):
    assert main(["simulate", str(tmp_path / "x.h5"), "--epm-paths", "planned", "--rate", "100"]) == 2
    assert "rig's rate" in capsys.readouterr().err
    assert main(["simulate", str(tmp_path / "x.h5"), "--epm-paths", "planned", "--moment-drift", "-2"]) == 2
    assert "without rig drift" in capsys.readouterr().err


def _parse(*argv):
    parser = argparse.ArgumentParser(prog="magfg live")
    live.configure(parser)
    return parser.parse_args(list(argv))


def test_live_plan_drives_the_emulated_arms_and_sends_the_targets(tmp_path, capsys):
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.settimeout(5.0)
    port = listener.getsockname()[1]
    record = tmp_path / "rec.h5"
    code = live.run(_parse("--emulate", "--plan", "--plan-targets", str(port), "--seconds", "3", "--seed", "3",
                           "--method", "ekf", "--quiet", "--record", str(record)), clock=SimClock(1000.0))
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert "planned" in printed and "balanced: yes" in printed
    line = listener.recv(65536).decode()
    listener.close()
    pose = parse_pose_line(line, 2)
    recording = read_recording(record)
    # The target sent is a pose the emulated arms then took (the recording pairs readings with them).
    distance = np.linalg.norm(recording.epm_position - pose.position, axis=(-1, -2)).min()
    assert distance < 5e-3  # m: within one sample's travel of a recorded pose


def test_live_plan_options_are_checked(capsys):
    assert live.run(_parse("--emulate", "--plan-targets", "9999", "--quiet")) == 2
    assert "give --plan too" in capsys.readouterr().err
    assert live.run(_parse("--bus", "1", "--plan", "--quiet")) == 2
    assert "--plan-targets" in capsys.readouterr().err


def test_study_summary_holds_the_keys_scripts_compare(tmp_path):
    params = active.Params(poses=3, iterations=3, chunk=3, smoother_poses=1, smoother_blocks=3, m_values=(1,),
                           candidates=8)
    active.run(params, tmp_path, Execution(jobs=1, backend="sequential", progress=False))
    summary = json.loads((tmp_path / "summary.json").read_text())
    for path in ("random", "planned", "planned_actuated"):
        for estimator in ("ekf", "smoother"):
            row = summary["m=1"][path][estimator]
            assert {"converged_fraction", "median_configurations"} <= set(row)
    assert summary["m=1"]["planned_actuated"]["ekf"]["constraint_fraction"] is not None
    assert (tmp_path / "active.png").exists() and "| m | path |" in (tmp_path / "report.md").read_text()


def test_the_runs_information_is_the_mean_of_its_blocks_own_log_det(rig):
    """The study's per-block information gain: each block's log det at the truth, averaged over the run;
    checked against the blocks' information computed one block-long run at a time."""
    rng = np.random.default_rng(3)
    params = active.Params(block=4)
    scenario = active._scenario(rig, params, 2, 2, [0, 2, 0], 3)
    rotation, position = scenario.rotation, scenario.position
    shape = (2,) + scenario.epm_position.shape
    run = argparse.Namespace(epm_position=np.broadcast_to(scenario.epm_position, shape).copy(),
                             epm_axis=np.broadcast_to(scenario.epm_axis, shape).copy())
    run.epm_position += rng.normal(scale=1e-3, size=shape)  # each sensor its own arms
    information = active._blocks_information(rig, params, rotation, position, run, scenario.epm_moment)
    mean = np.linalg.slogdet(information)[1].mean(axis=1)
    each = []
    for k in range(3):
        block = argparse.Namespace(epm_position=run.epm_position[:, k * 4:(k + 1) * 4],
                                   epm_axis=run.epm_axis[:, k * 4:(k + 1) * 4])
        information = active._blocks_information(rig, params, rotation, position, block, scenario.epm_moment)
        each.append(active._window(information[:, 0])["window_logdet"])
    np.testing.assert_allclose(mean, np.mean(each, axis=0), rtol=1e-12)
    assert np.all(np.ptp(each, axis=0) > 0.01)  # the blocks differ: a mean of one block would fail
