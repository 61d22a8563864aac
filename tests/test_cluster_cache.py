"""The chunk cache holds plain data: every study's chunk result round-trips bit for bit through
.npz, a cache entry cannot run code on load, and a study killed mid-run resumes from its cache."""

import dataclasses
import json
import os
import signal
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from magfg import cli
from magfg.cli import main
from magfg.commands import study as study_command
from magfg.studies import conditioning, motion, observer, observer10k
from magfg.studies.parallel import CacheError, Execution, decode, encode, load, _store
from magfg.studies.runs import Traces


def same(a, b):
    """Exactly the same value: same types all the way down, arrays with the same dtype, shape and bytes."""
    if type(a) is not type(b):
        return False
    if isinstance(a, (np.ndarray, np.generic)):
        return a.dtype == b.dtype and np.shape(a) == np.shape(b) and np.asarray(a).tobytes() == np.asarray(b).tobytes()
    if isinstance(a, float):
        return np.float64(a).tobytes() == np.float64(b).tobytes()  # NaN and -0.0 included
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, Traces):
        return all(same(getattr(a, k), getattr(b, k)) for k in Traces.__dataclass_fields__)
    return a == b


def untimed(value):
    """``value`` without its timing fields (dict keys that name seconds): all that may differ between two runs."""
    return {k: untimed(v) for k, v in value.items() if "seconds" not in k} if isinstance(value, dict) else value


def round_trip(value, tmp_path):
    path = tmp_path / "entry.npz"
    _store(path, encode(value))
    return load(path)


DTYPES = st.sampled_from([np.float64, np.float32, np.int64, np.int32, np.uint8, np.bool_, np.complex128])
ARRAYS = DTYPES.flatmap(lambda dtype: hnp.arrays(dtype, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=4)))
LEAVES = (ARRAYS | st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True)
          | st.text(max_size=8) | st.binary(max_size=8) | ARRAYS.map(lambda a: a.reshape(-1)[0] if a.size else np.float32(-0.0)))
RESULTS = st.recursive(LEAVES, lambda inner: st.lists(inner, max_size=3) | st.lists(inner, max_size=3).map(tuple)
                       | st.dictionaries(st.text(max_size=5), inner, max_size=3), max_leaves=12)


@settings(max_examples=60, deadline=None)
@given(RESULTS)
@example(struct.unpack("d", struct.pack("Q", 0x7FF8000000000001))[0])  # a NaN with a payload (found by hypothesis)
def test_any_plain_result_round_trips_exactly(tmp_path_factory, value):
    assert same(round_trip(value, tmp_path_factory.mktemp("codec")), value)


class _Captured(Exception):
    pass


def first_chunk(monkeypatch, module, params, rig, tmp_path):
    """The function and first task a study hands to ``run_chunks`` (the study stops there)."""
    seen = []

    def capture(function, tasks, execution, desc):
        seen.append((function, list(tasks)[0]))
        raise _Captured

    monkeypatch.setattr(module, "run_chunks", capture)
    with pytest.raises(_Captured):
        module.run(params, tmp_path / module.__name__, Execution(jobs=1, backend="sequential", progress=False), rig)
    return seen[0]


@pytest.mark.parametrize("module, sizes", [
    (observer10k, dict(poses=4, chunk=4, iterations=160, errors="realistic")),
    (conditioning, dict(grid=3, n_values=(2, 5))),
    (observer, dict(poses=3, m_values=(1,), n_values=(5,), budget=20)),
    (motion, dict(poses=2))])
def test_every_studys_chunk_result_round_trips_exactly(monkeypatch, rig, tmp_path, module, sizes):
    function, task = first_chunk(monkeypatch, module, dataclasses.replace(module.QUICK, **sizes), rig, tmp_path)
    result = function(**task)
    back = round_trip(result, tmp_path)
    assert same(back, result)
    assert not same(back, {"other": 1}) and not same(round_trip([1.0], tmp_path), [1])  # ``same`` can fail


@pytest.mark.parametrize("value, problem", [
    (np.array([object()]), "Python objects"), ({1: 2}, "keys must be str"), ({1, 2}, "type set"),
    (np.ma.masked_array([1.0]), "type MaskedArray")])
def test_results_that_are_not_plain_data_are_refused(value, problem):
    with pytest.raises(ValueError, match=problem):
        encode(value)


class _Exploit:
    """Would leave a file behind if a cache entry were ever unpickled."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_a_pickle_in_the_cache_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "code-ran"
    entry = tmp_path / "entry.npz"
    arrays = encode({"x": np.arange(3)})
    arrays["a0"] = np.array([_Exploit(marker)], dtype=object)  # what a hostile shared folder could hold
    np.savez(entry, **arrays)
    with pytest.raises(CacheError, match=f"{entry.name}.*--fresh"):
        load(entry)
    assert not marker.exists()
    for hostile in ({"layout": np.array(json.dumps({"format": 1, "root": {"dataclass": "os.system", "fields": []}}))},
                    {"layout": np.array("not json")}, {}):
        with pytest.raises(CacheError):
            decode(hostile)
    entry.write_bytes(b"truncated")
    with pytest.raises(CacheError, match="unreadable"):
        load(entry)


def test_a_killed_study_resumes_from_its_cache_and_ends_as_an_uninterrupted_one(monkeypatch, tmp_path):
    args = ["study", "observer10k", "--quick", "--poses", "8", "--chunk", "2", "--iterations", "160", "--diagnostics", "0",
            "--backend", "sequential", "--jobs", "1", "--no-progress"]  # 4 chunks
    out = tmp_path / "interrupted"
    cache = out / "cache"
    process = subprocess.Popen([sys.executable, "-m", "magfg.cli", *args, "--out", str(out)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        while process.poll() is None and len(list(cache.glob("*.npz"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        os.kill(process.pid, signal.SIGKILL)
    finally:
        process.wait(60)
    before = {p.name: p.stat().st_mtime_ns for p in cache.glob("*.npz")}
    assert 2 <= len(before) < 4 and not (out / "summary.json").exists(), "the run was not stopped mid-study"
    assert main([*args, "--out", str(out)]) == 0
    after = {p.name: p.stat().st_mtime_ns for p in cache.glob("*.npz")}
    assert len(after) == 4 and all(after[name] == mtime for name, mtime in before.items())  # cached chunks reused
    # Every entry, cached before the kill or after, is the chunk an uninterrupted run computes.
    function, tasks = chunks_of(monkeypatch, observer10k, [*args, "--no-cache", "--out", str(tmp_path / "tasks")])
    entries = [load(path) for path in cache.glob("*.npz")]
    assert len(tasks) == len(entries)
    for task in tasks:
        assert any(same(untimed(entry), untimed(function(**task))) for entry in entries), task


def chunks_of(monkeypatch, module, argv):
    """The function and all tasks of a study's (only) ``run_chunks`` call in ``magfg`` with ``argv``."""
    seen = []

    def capture(function, tasks, execution, desc):
        seen.append((function, list(tasks)))
        raise _Captured

    monkeypatch.setattr(module, "run_chunks", capture)
    with pytest.raises(_Captured):
        study_command.run(cli.build_parser("study").parse_args(argv))
    assert len(seen) == 1
    return seen[0]
