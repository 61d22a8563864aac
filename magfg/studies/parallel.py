"""Independent chunks of a study in parallel through joblib, cached on disk, with a progress bar.

``run_chunks(function, tasks, execution)`` calls ``function(**task)`` for every task.
Results already in the cache (``execution.cache_dir``, keyed by ``joblib.hash`` of the
function's name and the task's arguments) are loaded instead of recomputed, and each new
result is written as soon as it arrives, so an interrupted study resumes where it
stopped. The cache key does not see code changes: pass ``fresh`` to recompute.

Backends are joblib's: ``loky`` (local processes, the default), ``threading``,
``sequential``, and, for a cluster, ``dask`` (needs dask.distributed; ``address`` is
the scheduler, e.g. tcp://host:8786, default a local cluster) or ``ray`` (needs ray;
``address`` as for ``ray.init``).
"""

import os
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import joblib
from joblib import Parallel, delayed, parallel_config
from tqdm.auto import tqdm

BACKENDS = ("loky", "threading", "sequential", "dask", "ray")


@dataclass(frozen=True)
class Execution:
    """How to run a study's chunks: joblib backend and workers, cache, progress bars."""

    jobs: int = -1  # joblib n_jobs: -1 = one worker per core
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


@contextmanager
def _backend(execution):
    if execution.backend == "dask":
        try:
            from dask.distributed import Client
        except ImportError:
            raise ValueError("backend 'dask' needs dask.distributed: pip install 'dask[distributed]'") from None
        client = Client(execution.address) if execution.address else Client()
        try:
            with parallel_config(backend="dask"):
                yield
        finally:
            client.close()
    elif execution.backend == "ray":
        try:
            import ray
            from ray.util.joblib import register_ray
        except ImportError:
            raise ValueError("backend 'ray' needs ray: pip install 'ray[default]'") from None
        ray.init(address=execution.address, ignore_reinit_error=True)
        register_ray()
        with parallel_config(backend="ray", n_jobs=execution.jobs):
            yield
    else:
        with parallel_config(backend=execution.backend, n_jobs=execution.jobs):
            yield


def _call(index, function, task):
    return index, function(**task)


def _store(path, result):
    """Write atomically, so an interrupted run never leaves a truncated cache entry."""
    partial = path.with_suffix(f".{os.getpid()}.partial")
    joblib.dump(result, partial)
    partial.replace(path)


def run_chunks(function, tasks, execution, desc):
    """[function(**task) for task in tasks], in parallel and cached; results in task order."""
    tasks = list(tasks)
    paths = [None] * len(tasks)
    results = [None] * len(tasks)
    todo = list(range(len(tasks)))
    if execution.cache_dir is not None:
        cache = Path(execution.cache_dir)
        cache.mkdir(parents=True, exist_ok=True)
        name = f"{function.__module__}.{function.__qualname__}"
        paths = [cache / f"{name}-{joblib.hash((name, task))}.pkl" for task in tasks]
        if not execution.fresh:
            todo = [i for i in todo if not paths[i].exists()]
            for i in set(range(len(tasks))) - set(todo):
                results[i] = joblib.load(paths[i])
    # ray's joblib backend cannot stream results; the others hand them over as they finish.
    return_as = "list" if execution.backend == "ray" else "generator_unordered"
    with tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc=desc, disable=not execution.progress,
              unit="chunk", leave=False) as bar:
        if todo:
            with _backend(execution):
                for index, result in Parallel(return_as=return_as)(delayed(_call)(i, function, tasks[i]) for i in todo):
                    results[index] = result
                    if paths[index] is not None:
                        _store(paths[index], result)
                    bar.update()
    return results
