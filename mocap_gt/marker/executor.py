"""Where the tasks of a batch run: in this process (``local``), in worker processes on this
machine (``processes``, ``--jobs N``) or on a Ray cluster (``ray``, :mod:`.executor_ray`, the
optional extra ``pip install "mocap-gt[ray]"``, imported only when chosen).

A task is ``fn(item, report) -> result``: ``fn`` a module-level function (pickled by name),
``item`` and the result picklable, ``report(kind, n)`` its progress: ``("start", expected
frames)`` once per attempt, then ``("frames", n_new)``. :meth:`Executor.map` runs the tasks and
yields ``(key, result)`` in the driver in completion order, so the driver alone does the
bookkeeping (manifest, log). A task whose worker died more often than the executor retries
yields ``(key, TaskLost(reason))``; an exception raised by ``fn`` itself is re-raised in the
driver (domain errors belong in the result). The shared types are in :mod:`.executor_base`.
"""
from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Callable

from ..core.errors import InputError
# re-exported: callers import the executor API from here
from .executor_base import (_NO_RAY, EXECUTORS, BatchedReport, Executor,  # noqa: F401
                            ExecutorConfig, OnProgress, TaskLost, TaskResources)


class LocalExecutor(Executor):
    """Every task in this process, one after the other."""

    name = "local"

    def map(self, fn, items, on_progress=None, resources=None):
        for key, item in items.items():
            yield key, fn(item, _reporter(key, on_progress))


def _reporter(key, on_progress: OnProgress | None) -> Callable[[str, int], None]:
    if on_progress is None:
        return lambda kind, n: None
    return lambda kind, n: on_progress(key, kind, n)



# progress from worker processes: (key, kind, n) on a multiprocessing queue
_progress_q = None
_parent_pid: int | None = None


def parent_alive() -> bool:
    """False in a worker process whose parent (the run) is gone; True elsewhere."""
    return _parent_pid is None or os.getppid() == _parent_pid


def _watch_parent():
    """Worker thread: exit as soon as the parent process is gone (kill -9 of the run), so no
    worker finishes a scene into a dataset whose run has ended."""
    while True:
        time.sleep(0.25)
        if not parent_alive():
            os._exit(3)


def _init_worker(q, parent_pid: int | None = None):
    global _progress_q, _parent_pid
    # Ctrl-C reaches the whole process group: the driver stops the workers (no traceback here)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _progress_q, _parent_pid = q, parent_pid
    if parent_pid is not None:
        threading.Thread(target=_watch_parent, daemon=True, name="mocap-gt-parent-watch").start()


def _call_in_worker(fn, key, item):
    q = _progress_q
    report = BatchedReport(lambda msg: q.put((key, *msg)) if q is not None else None)
    res = fn(item, report)
    report.flush()
    return res


def _stop_pool(ex: ProcessPoolExecutor):
    """Stop a pool now (Ctrl-C, SIGTERM of the run, an error in the driver): pending tasks
    cancelled, running workers terminated (the pool would otherwise wait for their scenes)."""
    procs = list((getattr(ex, "_processes", None) or {}).values())
    ex.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(5)


class ProcessExecutor(Executor):
    """Tasks in ``jobs`` worker processes of this machine (spawned: no fork of a process with
    decoder/writer threads); progress through a queue pumped by a driver thread (not a
    Manager: no server process that could outlive the run). Workers ignore Ctrl-C, exit when
    the driver is gone and are terminated when the driver stops early."""

    name = "processes"

    def __init__(self, jobs: int):
        if jobs < 1:
            raise InputError(f"--jobs must be >= 1, got {jobs}")
        self.jobs = jobs

    def map(self, fn, items, on_progress=None, resources=None):
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        stop = threading.Event()

        def pump():
            while not stop.is_set() or not q.empty():
                try:
                    key, kind, n = q.get(timeout=0.1)
                except queue.Empty:
                    continue
                except (EOFError, OSError, ValueError):
                    return
                if on_progress is not None:
                    on_progress(key, kind, n)

        th = threading.Thread(target=pump, daemon=True)
        th.start()
        ex = ProcessPoolExecutor(max_workers=self.jobs, mp_context=ctx, initializer=_init_worker,
                                 initargs=(q, os.getpid()))
        try:
            futs = {ex.submit(_call_in_worker, fn, key, item): key for key, item in items.items()}
            for f in as_completed(futs):
                yield futs[f], f.result()
        except BaseException:   # GeneratorExit included: the driver stopped consuming
            _stop_pool(ex)
            raise
        else:
            ex.shutdown(wait=True)
        finally:
            stop.set()
            th.join()
            q.close()
            q.cancel_join_thread()

def make_executor(cfg: ExecutorConfig, out_dir=None, inputs: tuple = ()) -> Executor:
    """The executor of ``cfg``. With Ray on several machines, every node must see the folder
    ``out_dir`` the workers write into (None: they write nothing) and the ``inputs`` paths
    (checked by a probe task per node)."""
    if cfg.name == "local":
        return LocalExecutor()
    if cfg.name == "processes":
        return ProcessExecutor(cfg.jobs)
    try:  # the optional extra: imported only when chosen
        from . import executor_ray
    except ImportError as e:
        if (e.name or "").split(".")[0] != "ray":
            raise
        raise InputError(_NO_RAY) from None
    return executor_ray.RayExecutor(cfg, out_dir, inputs)
