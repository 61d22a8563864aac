"""Studies on a dask.distributed LocalCluster (2 worker processes, 1 thread each, loopback tcp):
the same summaries as loky, also when a worker is killed mid-study, and the sweep command."""

import csv
import dataclasses
import json
import os
import signal
import threading
import time

import pytest
from dask.distributed import Client, LocalCluster

from magfg.cli import main
from magfg.studies import observer
from magfg.studies.parallel import Execution

QUICK = ["--quick", "--no-progress"]
OBSERVER10K = ["study", "observer10k", *QUICK, "--poses", "40", "--chunk", "10", "--diagnostics", "20"]  # 8 chunks in all
PATIENCE = 600.0  # s: generous, for a loaded machine; nothing here is timed


@pytest.fixture(scope="module")
def cluster():
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", protocol="tcp",
                      dashboard_address=None) as local:
        yield local


def summary(out):
    """summary.json without its timing fields (keys that name seconds: the only ones that may differ)."""
    def strip(value):
        return {k: strip(v) for k, v in value.items() if "seconds" not in k} if isinstance(value, dict) else value
    return strip(json.loads((out / "summary.json").read_text()))


def on_dask(cluster):
    return ["--backend", "dask", "--address", cluster.scheduler_address]


@pytest.fixture(scope="module")
def loky_observer10k(tmp_path_factory):
    out = tmp_path_factory.mktemp("loky") / "observer10k"
    assert main([*OBSERVER10K, "--backend", "loky", "--jobs", "2", "--no-cache", "--out", str(out)]) == 0
    return summary(out)


def test_observer10k_on_dask_is_identical_to_loky(cluster, loky_observer10k, tmp_path):
    assert main([*OBSERVER10K, *on_dask(cluster), "--out", str(tmp_path)]) == 0
    assert summary(tmp_path) == loky_observer10k
    assert list((tmp_path / "cache").glob("*.npz"))  # the chunks went through the cache


def test_conditioning_on_dask_is_identical_to_loky(cluster, tmp_path):
    args = ["study", "conditioning", *QUICK, "--no-cache"]
    assert main([*args, "--backend", "loky", "--jobs", "2", "--out", str(tmp_path / "loky")]) == 0
    assert main([*args, *on_dask(cluster), "--out", str(tmp_path / "dask")]) == 0
    assert summary(tmp_path / "dask") == summary(tmp_path / "loky")


def test_the_sweep_fans_a_4x4x2_grid_out_over_the_cluster(cluster, rig, tmp_path):
    """The quick observer study (the paper's EKF and the smoother's 2 poses) at 32 grid points;
    its wall time is bench_cluster.py's figure, not this test's."""
    grid = ["m=1,2,3,4", "n=1,5,10,20", "errors=none,realistic"]
    assert main(["study", "sweep", "--study", "observer", *QUICK, *on_dask(cluster), "--grid", *grid,
                 "--out", str(tmp_path)]) == 0
    with open(tmp_path / "sweep.csv") as file:
        rows = list(csv.DictReader(file))
    cells = {(r["m"], r["n"], r["errors"]) for r in rows}
    assert len(rows) == 64 and len(cells) == 32 and {r["estimator"] for r in rows} == {"ekf", "smoother"}
    markdown = (tmp_path / "sweep.md").read_text()
    assert markdown.count("\n| ") == 65 and (tmp_path / "sweep.png").stat().st_size > 10_000
    point = tmp_path / "points" / "m=3_n=10_errors=realistic"  # summary and report; the sweep draws the figure
    assert sorted(f.name for f in point.iterdir()) == ["report.md", "summary.json"]
    assert "Not drawn: a point of a sweep" in (point / "report.md").read_text()
    # The oracle: one grid point run on its own, in this process.
    params = dataclasses.replace(observer.QUICK, m_values=(3,), n_values=(10,), errors="realistic")
    alone = observer.run(params, tmp_path / "alone", Execution(jobs=1, backend="sequential", progress=False), rig)
    for estimator in ("ekf", "smoother"):
        row = next(r for r in rows if (r["m"], r["n"], r["errors"], r["estimator"]) == ("3", "10", "realistic", estimator))
        for metric in ("converged_fraction", "median_final_position_error"):
            assert float(row[metric]) == pytest.approx(alone[estimator][metric]["m=3"]["n=10"], rel=0, nan_ok=True)
    assert summary(tmp_path / row["folder"]) == summary(tmp_path / "alone")


def test_a_worker_killed_mid_study_changes_nothing(cluster, loky_observer10k, tmp_path):
    """One worker process is killed (SIGKILL, by pid) while it computes a chunk; its chunks run elsewhere."""
    with Client(cluster.scheduler_address) as client:
        pids = client.run(os.getpid)  # worker address -> process id
        status = {}
        run = threading.Thread(target=lambda: status.update(code=main([*OBSERVER10K, *on_dask(cluster),
                                                                        "--out", str(tmp_path)])))
        run.start()
        killed, deadline = None, time.monotonic() + PATIENCE
        while killed is None and run.is_alive() and time.monotonic() < deadline:
            busy = [worker for worker, keys in client.processing().items() if keys and worker in pids]
            if busy and list((tmp_path / "cache").glob("*.npz")):  # mid-study: some chunks done, one running
                os.kill(pids[busy[0]], signal.SIGKILL)
                killed = busy[0]
            time.sleep(0.01)
        run.join(PATIENCE)
        assert killed is not None, "the study ended before a worker could be killed"
        assert status["code"] == 0
        assert summary(tmp_path) == loky_observer10k
        assert killed not in client.scheduler_info()["workers"]  # that worker really died (its nanny starts another)
