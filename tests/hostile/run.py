"""Run ``magfg localize`` on corpus items in isolated worker processes; classify each run.

Each worker process builds an item's file and calls ``magfg.cli.main(["localize", ...])``
in-process once per method, its output captured. The parent gives every (item, method) run
``timeout`` seconds; a worker that overruns is killed (a *hang*), one that dies is a
*crash*, and either way a fresh worker takes over the item's remaining methods. Outcomes:

- ``traceback``: an exception escaped ``main`` or the output holds "Traceback";
- ``crash`` / ``hang``: the worker process died / overran the timeout;
- ``refused``: exit 2 with an ``error:`` message (a clean refusal);
- ``no_ok``: exit 1 (ran, no estimate ok);
- ``ran``: exit 0;
- ``other_exit``: any other exit status, or exit 2 without a message.

Runs that wrote an estimate CSV also get an ``OkVerdict`` (see ``judge``).
"""

import contextlib
import io
import multiprocessing
import os
import time
import traceback
import warnings
from collections import deque
from dataclasses import asdict
from multiprocessing.connection import wait
from pathlib import Path

from hostile.corpus import make_item, write_item
from hostile.judge import judge_csv
from magfg.cli import main

METHOD_ARGS = {
    "smoother": ["--method", "smoother"],
    "batch": ["--method", "batch"],
    "batch_static": ["--method", "batch", "--static"],
    "ekf": ["--method", "ekf"],
}
OUTCOMES = ("traceback", "crash", "hang", "other_exit", "refused", "no_ok", "ran")
FAILURES = ("traceback", "crash", "hang", "other_exit")
PRELOAD = ["magfg.cli", "magfg.commands.localize", "hostile.corpus", "hostile.judge", "gtsam", "h5py", "scipy.optimize"]


def methods_for(item):
    """The methods a corpus item is run with: batch --static only where the sensor is static."""
    return [m for m in METHOD_ARGS if m != "batch_static" or item.static]


def command_line(path, method):
    """The ``magfg`` arguments of one run (without the output CSV)."""
    return ["localize", str(path), *METHOD_ARGS[method], "--quiet"]


def _last_line(text):
    lines = [line for line in text.strip().splitlines() if line.strip()]
    return lines[-1].strip() if lines else ""


def _where(formatted):
    """'file:line in function' of the innermost frame of a formatted traceback."""
    frames = [line.strip() for line in formatted.splitlines() if line.strip().startswith('File "')]
    return frames[-1] if frames else ""


def run_method(item, path, method, workdir):
    """Run one ``magfg localize`` in this process; a plain dict describing what happened."""
    out_csv = Path(workdir) / f"est-{os.getpid()}.csv"
    out_csv.unlink(missing_ok=True)
    stdout, stderr, escaped, escaped_message = io.StringIO(), io.StringIO(), "", ""
    start = time.perf_counter()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr), \
            warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            code = main(command_line(path, method) + ["--out", str(out_csv)])
        except SystemExit as exc:
            code = exc.code
        except Exception as exc:  # noqa: BLE001 - an escaping exception is exactly what we count
            escaped, code = traceback.format_exc(), None
            first = str(exc).strip().splitlines()
            escaped_message = f"{type(exc).__name__}: {first[0] if first else ''}"
    result = {"elapsed": time.perf_counter() - start, "code": code, "warnings": len(caught),
              "warning": str(caught[0].message)[:200] if caught else ""}
    text = (stdout.getvalue() + stderr.getvalue()).replace(str(path), "REC.h5")
    error_text = stderr.getvalue().replace(str(path), "REC.h5")
    if escaped or "Traceback" in text:
        formatted = escaped.replace(str(path), "REC.h5") or text[text.index("Traceback"):]
        message = escaped_message.replace(str(path), "REC.h5") or _last_line(formatted)
        result.update(outcome="traceback", message=message[:300], where=_where(formatted))
    elif code == 0:
        result.update(outcome="ran", message="")
    elif code == 1:
        result.update(outcome="no_ok", message=_last_line(error_text)[:300])
    elif code == 2 and "error:" in error_text:
        result.update(outcome="refused", message=_last_line(error_text)[:300])
    else:
        result.update(outcome="other_exit", message=f"exit {code!r}: {_last_line(text)[:300]}")
    if out_csv.exists():
        result.update(asdict(judge_csv(out_csv, item.truth_t, item.truth_position)))
        out_csv.unlink()
    return result


def _worker_loop(conn, workdir):
    """Worker process: (seed, index, methods or None for all that apply) tasks in;
    ("plan"|"start"|"result"|"done"|"error", ...) messages out."""
    log = os.open(Path(workdir) / f"worker-{os.getpid()}.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    os.dup2(log, 1)  # stray C-level output of the libraries must not garble the parent's terminal
    os.dup2(log, 2)
    while True:
        task = conn.recv()
        if task is None:
            return
        seed, index, methods = task
        try:
            item = make_item(seed, index)
            path = write_item(item, Path(workdir) / f"item-{seed}-{index}-{os.getpid()}.h5")
        except Exception:  # noqa: BLE001 - a generator bug: report it, it is not magfg's
            conn.send(("error", traceback.format_exc()))
            continue
        if methods is None:
            methods = methods_for(item)
            conn.send(("plan", methods))
        for method in methods:
            conn.send(("start", method))
            conn.send(("result", method, {**run_method(item, path, method, workdir), "detail": item.detail}))
        path.unlink()
        conn.send(("done",))


class _Worker:
    def __init__(self, ctx, workdir):
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_loop, args=(child, str(workdir)), daemon=True)
        self.process.start()
        child.close()
        self.task = None  # (seed, index, methods) being run
        self.method = None  # the method running now
        self.started = 0.0  # time.monotonic() when it started

    def assign(self, task):
        self.task, self.method, self.started = task, None, time.monotonic()
        self.conn.send(task)

    def remaining(self):
        """The task's methods after the one that is running (for a replacement worker)."""
        seed, index, methods = self.task
        after = methods[methods.index(self.method) + 1:] if self.method in methods else methods
        return (seed, index, after)

    def stop(self, kill=False):
        if kill:
            self.process.kill()
        else:
            with contextlib.suppress(OSError):
                self.conn.send(None)
        self.process.join(timeout=10)
        self.conn.close()


def run_corpus(tasks, workdir, workers=2, timeout=120.0, item_done=None):
    """Yield (seed, index, method, result dict) for every run of ``tasks``.

    A task is (seed, index, methods), methods None for ``methods_for(item)``; ``item_done()``
    is called once per finished item.
    """
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)
    pending = deque(tasks)
    pool = [_Worker(ctx, workdir) for _ in range(max(1, min(workers, len(pending))))]
    try:
        while pending or any(w.task for w in pool):
            for w in pool:
                if w.task is None and pending:
                    w.assign(pending.popleft())
            busy = [w for w in pool if w.task]
            now = time.monotonic()
            wait([w.conn for w in busy] + [w.process.sentinel for w in busy],
                 timeout=max(0.0, min(w.started + timeout - now for w in busy)))
            for i, w in enumerate(pool):
                if w.task is None:
                    continue
                seed, index, _ = w.task
                if w.conn.poll():
                    try:
                        message = w.conn.recv()
                    except (EOFError, OSError):
                        message = ("died",)
                    if message[0] == "plan":
                        w.task = (seed, index, message[1])
                        continue
                    if message[0] == "start":
                        w.method, w.started = message[1], time.monotonic()
                        continue
                    if message[0] == "result":
                        yield seed, index, message[1], message[2]
                        continue
                    if message[0] == "done":
                        w.task = None
                        if item_done:
                            item_done()
                        continue
                    if message[0] == "error":
                        raise RuntimeError(f"corpus generator failed on item {seed}/{index}:\n{message[1]}")
                if not w.process.is_alive() or time.monotonic() - w.started > timeout:
                    outcome = "hang" if w.process.is_alive() else "crash"
                    w.stop(kill=True)
                    if w.method is None:
                        raise RuntimeError(f"worker {outcome} while building corpus item {seed}/{index}")
                    yield seed, index, w.method, {
                        "outcome": outcome, "code": None, "elapsed": time.monotonic() - w.started,
                        "message": f"worker exit code {w.process.exitcode}" if outcome == "crash"
                        else f"no answer in {timeout:g} s"}
                    rest = w.remaining()
                    if rest[2]:
                        pending.appendleft(rest)
                    elif item_done:
                        item_done()
                    pool[i] = _Worker(ctx, workdir)
    finally:
        for w in pool:
            w.stop(kill=w.task is not None)
