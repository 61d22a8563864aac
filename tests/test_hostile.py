"""Issue 8's hostile-input target on a seeded subset of the corpus in tests/hostile/.

The first two items of every mutation kind (malformed files and valid-but-wrong data) of
the benchmark's corpus (seed 0), each run with every method through ``magfg.cli.main`` in a
worker process: no traceback, crash, hang or odd exit, and no estimate marked ``ok`` more
than 20 mm and 5 σ off the truth. The full corpus (2,000 items) is
``benchmarks/bench_hostile.py --items 2000 --seed 0``.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hostile.corpus import KINDS, make_item
from hostile.judge import judge_csv
from hostile.report import Record, failure_groups, is_failure
from hostile.run import run_corpus
from magfg.core.estimate import Estimate
from magfg.io.estimates import write_estimates_csv

SEED = 0  # the benchmark's corpus
ITEMS = 2 * len(KINDS)
# Items of the full corpus that once failed, with the method that failed: an arm dropout right after
# a moving sensor's fix (a traceback), EPM pose jumps under a still sensor or a turning one without a
# gyro (confidently wrong poses), sign-flipped fields where a search with twice today's budget found
# confidently wrong "fixes".
REGRESSIONS = ((1402, "smoother"), (947, "batch"), (1139, "smoother"), (1283, "batch"), (1883, "batch"), (65, "smoother"),
               (1025, "smoother"), (275, "smoother"), (1883, "smoother"))
TIMEOUT = 300.0  # s per run; a normal run takes about a second, so only a real hang reaches it


def test_corpus_items_are_deterministic():
    a, b = make_item(SEED, 5), make_item(SEED, 5)
    assert a.kind == b.kind and a.detail == b.detail
    assert a.datasets.keys() == b.datasets.keys()
    for path, value in a.datasets.items():
        np.testing.assert_array_equal(value, b.datasets[path], err_msg=path)


def _estimate(position, rotation, position_sigma_sensor, quality="ok"):
    covariance = np.diag(np.r_[np.full(3, 1e-4), np.square(position_sigma_sensor)])
    return Estimate(t=0.0, rotation=rotation, position=np.asarray(position, float), covariance=covariance,
                    quality=quality)


def test_judge_uses_sigma_along_the_error_in_the_world_frame(tmp_path):
    # Sensor x is world y: σ is 10 mm along sensor x (world y), 1 mm in the other directions.
    rotation = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    sigma = [0.010, 0.001, 0.001]
    estimates = [
        _estimate([0.0, 0.030, 0.0], rotation, sigma),  # 30 mm along world y = 3 σ: not confidently wrong
        _estimate([0.030, 0.0, 0.0], rotation, sigma),  # 30 mm along world x = 30 σ: confidently wrong
        _estimate([0.0, 0.0, 0.015], rotation, sigma),  # 15 mm = 15 σ but under 20 mm: not
        _estimate([0.0, 0.0, 0.500], rotation, sigma, quality="poor_fit"),  # not ok: not judged
    ]
    path = tmp_path / "est.csv"
    write_estimates_csv(path, estimates)
    verdict = judge_csv(path, np.array([0.0]), np.zeros((1, 3)))
    assert (verdict.estimates, verdict.ok, verdict.wrong) == (4, 3, 1)
    np.testing.assert_allclose(verdict.wrong_error, 0.030, rtol=1e-6)
    np.testing.assert_allclose(verdict.wrong_sigma, 0.001, rtol=1e-4)


def test_hostile_corpus_subset(tmp_path):
    tasks = [(SEED, index, None) for index in range(ITEMS)] + [(SEED, index, (method,)) for index, method in REGRESSIONS]
    records = [Record(seed, index, KINDS[index % len(KINDS)], result.get("detail", ""), method, result)
               for seed, index, method, result in run_corpus(tasks, tmp_path, workers=2, timeout=TIMEOUT)]
    assert {r.kind for r in records} == set(KINDS)
    assert {r.index for r in records} == set(range(ITEMS)) | {index for index, _ in REGRESSIONS}
    failures = [r for r in records if is_failure(r)]
    if failures:
        pytest.fail(f"{len(failures)} of {len(records)} runs fail issue 8's target:\n" + "\n".join(failure_groups(failures)),
                    pytrace=False)
