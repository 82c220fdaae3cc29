"""The executor a run asks for: in-process, worker processes (``--jobs``) or Ray
(``--executor ray``, the optional extra). Separate from ``executor.py`` so that the Ray module,
which builds on its base classes, is imported only from here (no import cycle)."""
from __future__ import annotations

from ..core.errors import InputError
from .executor import NO_RAY, Executor, ExecutorConfig, LocalExecutor, ProcessExecutor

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
        raise InputError(NO_RAY) from None
    return executor_ray.RayExecutor(cfg, out_dir, inputs)
