"""Independent chunks of a study in parallel, cached on disk as plain data, with a progress bar.

``run_chunks(function, tasks, execution)`` calls ``function(**task)`` for every task.
Results already in the cache (``execution.cache_dir``, keyed by ``joblib.hash`` of the
function's name and the task's arguments) are loaded instead of recomputed, and each new
result is written as soon as it arrives, so an interrupted study resumes where it
stopped. The cache key does not see code changes: pass ``fresh`` to recompute.

A chunk's result leaves its worker already encoded as plain arrays (``encode``) and is
decoded once on arrival (``decode``), so a fresh result and a cached one are the same
bytes. Cache entries are NumPy ``.npz`` files read with ``allow_pickle=False``: loading a
shared output folder cannot run code. What a chunk may return is listed in ``encode``.

Every chunk draws its random numbers from seeds in its own task (the studies pass
``seed=[seed, chunk index]`` or the cell's key), never from the worker's state, so the
results do not depend on the backend, the number of workers, or which worker ran a chunk.
A chunk runs numba's kernels on its own thread only (``numba.set_num_threads(1)``): the
workers already fill the cores.

Backends: joblib's ``loky`` (local processes, the default), ``threading`` and
``sequential``; ``dask`` (``pip install "magfg[cluster]"``), the supported cluster engine:
each chunk is one ``dask.distributed`` task, submitted to the scheduler at ``address``
(e.g. tcp://host:8786; default a local cluster of ``jobs`` single-threaded worker
processes); a chunk whose worker dies is recomputed on another worker by the scheduler.
``ray`` (needs ray; ``address`` as for ``ray.init``) goes through joblib's ray backend.
"""

import dataclasses
import json
import os
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import joblib
import numba
import numpy as np
from joblib import Parallel, delayed, parallel_config
from tqdm.auto import tqdm

from magfg.studies.runs import Traces

BACKENDS = ("loky", "threading", "sequential", "dask", "ray")
CACHE_FORMAT = 1  # version of the .npz layout written by ``encode``
DATACLASSES = {cls.__name__: cls for cls in (Traces,)}  # the only classes a cache entry may rebuild
CONNECT_TIMEOUT = 30.0  # s to reach a dask scheduler


class CacheError(ValueError):
    """A cache entry that is not a chunk result written by ``encode``."""


@dataclass(frozen=True)
class Execution:
    """How to run a study's chunks: backend and workers, cache, progress bars."""

    jobs: int = -1  # joblib n_jobs (-1 = one worker per core); dask without address: local workers
    backend: str = "loky"
    address: str | None = None  # dask scheduler or ray cluster address
    cache_dir: Path | None = None  # None: no cache
    fresh: bool = False  # ignore cached results (and overwrite them)
    progress: bool = True

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ValueError(f"unknown backend {self.backend!r}; choose one of {BACKENDS}")
        if self.jobs == 0:
            raise ValueError("jobs must be a positive number of workers or negative (joblib's n_jobs), not 0")


# --- plain-data encoding of chunk results -------------------------------------------------------------------------


def encode(result):
    """``result`` as arrays {name: ndarray} that ``np.savez`` stores and ``decode`` rebuilds exactly.

    A result may be built from: ndarrays (any dtype but object; exact ``np.ndarray`` only,
    no subclass), NumPy scalars, None, bool, int, float, str, bytes, lists, tuples, dicts
    with str keys, and the dataclasses in ``DATACLASSES``. The structure goes into the
    entry ``layout`` as JSON; arrays keep their dtype, shape and bytes, and so do floats (stored
    as float64 scalars: JSON would turn every NaN into the one canonical NaN).
    """
    arrays = {}

    def store(value, tag):
        value = np.asarray(value)
        if value.dtype.hasobject:
            raise ValueError(f"a chunk result holds an array of Python objects ({value.dtype}); only plain arrays can be cached")
        name = f"a{len(arrays)}"
        arrays[name] = value
        return {tag: name}

    def layout(value):
        if value is None or type(value) in (bool, int, str):
            return {"value": value}
        if type(value) is float:  # as a float64, not in the JSON: a NaN keeps its payload bits
            return store(np.float64(value), "float")
        if type(value) is np.ndarray:
            return store(value, "array")
        if isinstance(value, np.generic):
            return store(value, "scalar")
        if isinstance(value, bytes):
            return store(np.frombuffer(value, dtype=np.uint8), "bytes")
        if type(value) in (list, tuple):
            return {type(value).__name__: [layout(v) for v in value]}
        if type(value) is dict:
            if not all(isinstance(k, str) for k in value):
                raise ValueError(f"a chunk result's dict keys must be str, got {sorted(map(repr, value))[:3]}")
            return {"dict": [[k, layout(v)] for k, v in value.items()]}
        if DATACLASSES.get(type(value).__name__) is type(value):
            return {"dataclass": type(value).__name__,
                    "fields": [[f.name, layout(getattr(value, f.name))] for f in dataclasses.fields(value)]}
        raise ValueError(f"a chunk result of type {type(value).__name__} cannot be cached as plain data "
                         f"(see magfg.studies.parallel.encode)")

    root = layout(result)
    arrays["layout"] = np.array(json.dumps({"format": CACHE_FORMAT, "root": root}))
    return arrays


def decode(arrays):
    """The result ``encode`` turned into ``arrays``; CacheError if they are not such arrays."""
    try:
        head = json.loads(str(arrays["layout"][()]))
        if head.get("format") != CACHE_FORMAT:
            raise CacheError(f"cache format {head.get('format')!r}, expected {CACHE_FORMAT}")
        return _rebuild(head["root"], arrays)
    except CacheError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise CacheError(f"not a chunk result written by magfg ({type(exc).__name__}: {exc})") from None


def _rebuild(node, arrays):
    (tag, content), *rest = node.items()
    if tag == "value" and not rest:
        return content
    if tag == "array":
        return arrays[content]
    if tag == "scalar":
        return arrays[content][()]
    if tag == "float":
        return float(arrays[content][()])
    if tag == "bytes":
        return arrays[content].tobytes()
    if tag == "list":
        return [_rebuild(v, arrays) for v in content]
    if tag == "tuple":
        return tuple(_rebuild(v, arrays) for v in content)
    if tag == "dict":
        return {k: _rebuild(v, arrays) for k, v in content}
    if tag == "dataclass" and content in DATACLASSES:
        return DATACLASSES[content](**{k: _rebuild(v, arrays) for k, v in node["fields"]})
    raise CacheError(f"unknown entry {tag!r}: {str(content)[:60]}")


def load(path):
    """A cached chunk result from ``path`` (.npz, never unpickled)."""
    try:
        with np.load(path, allow_pickle=False) as entry:
            arrays = {name: entry[name] for name in entry.files}
        return decode(arrays)
    except (CacheError, ValueError, OSError, EOFError) as exc:
        raise CacheError(f"cache entry {path} is unreadable ({exc}); delete it or rerun with --fresh") from None


def _store(path, arrays):
    """Write atomically, so an interrupted run never leaves a truncated cache entry."""
    partial = path.with_suffix(f".{os.getpid()}.partial")
    with open(partial, "wb") as file:
        np.savez(file, **arrays)
    partial.replace(path)


# --- backends -------------------------------------------------------------------------------------------------------


def _call(function, task):
    """Run one chunk and encode its result (in the worker), numba's kernels on this one thread: the
    workers already fill the cores (the kernels' threaded paths give the same numbers either way)."""
    threads = numba.get_num_threads()
    numba.set_num_threads(1)  # for this thread only
    try:
        return encode(function(**task))
    finally:
        numba.set_num_threads(threads)


def _dask():
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise ValueError('backend \'dask\' needs dask.distributed: pip install "magfg[cluster]"') from None
    return Client, as_completed


@contextmanager
def dask_client(execution):
    """A ``dask.distributed.Client`` on ``execution.address``, or on a new local cluster."""
    Client, _ = _dask()
    if execution.address:
        try:
            client = Client(execution.address, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError) as exc:
            raise ValueError(f"cannot reach the dask scheduler at {execution.address}: {exc}") from None
    else:
        workers = execution.jobs if execution.jobs > 0 else max(1, (os.cpu_count() or 1) + 1 + execution.jobs)
        client = Client(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    try:
        yield client
    finally:
        client.close()


def _dask_results(execution, function, tasks, todo, keys):
    """(index, encoded result) for tasks ``todo`` as they finish on the dask cluster."""
    _, as_completed = _dask()
    with dask_client(execution) as client:
        futures = {client.submit(_call, function, tasks[i], key=keys[i], pure=False): i for i in todo}
        for future in as_completed(futures):
            yield futures[future], future.result()
            future.release()


@contextmanager
def _joblib_backend(execution):
    if execution.backend == "ray":
        try:
            import ray
            from ray.util.joblib import register_ray
        except ImportError:
            raise ValueError("backend 'ray' needs ray: pip install 'ray[default]'") from None
        ray.init(address=execution.address, ignore_reinit_error=True)
        register_ray()
    with parallel_config(backend=execution.backend, n_jobs=execution.jobs):
        yield


def _joblib_results(execution, function, tasks, todo):
    # ray's joblib backend cannot stream results; the others hand them over as they finish.
    return_as = "list" if execution.backend == "ray" else "generator_unordered"
    with _joblib_backend(execution):
        yield from Parallel(return_as=return_as)(delayed(_indexed)(i, function, tasks[i]) for i in todo)


def _indexed(index, function, task):
    return index, _call(function, task)


def run_chunks(function, tasks, execution, desc):
    """[function(**task) for task in tasks], in parallel and cached; results in task order."""
    tasks = list(tasks)
    name = f"{function.__module__}.{function.__qualname__}"
    keys = [f"{name}-{joblib.hash((name, task))}" for task in tasks]
    paths = [None] * len(tasks)
    results = [None] * len(tasks)
    todo = list(range(len(tasks)))
    if execution.cache_dir is not None:
        cache = Path(execution.cache_dir)
        cache.mkdir(parents=True, exist_ok=True)
        paths = [cache / f"{key}.npz" for key in keys]
        if not execution.fresh:
            todo = [i for i in todo if not paths[i].exists()]
            for i in set(range(len(tasks))) - set(todo):
                results[i] = load(paths[i])
    with tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc=desc, disable=not execution.progress,
              unit="chunk", leave=False) as bar:
        if todo:
            stream = (_dask_results(execution, function, tasks, todo, keys) if execution.backend == "dask"
                      else _joblib_results(execution, function, tasks, todo))
            for index, arrays in stream:
                results[index] = decode(arrays)
                if paths[index] is not None:
                    _store(paths[index], arrays)
                bar.update()
    return results
