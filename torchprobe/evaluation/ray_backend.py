"""Ray backend of the evaluation: one Ray task per chunk (``backend: ray``).

The only module that imports Ray (the optional extra ``pip install
torchprobe[ray]``). With ``ray_address`` it joins that cluster (every node
needs torchprobe installed, same version); without it, it starts a private
local Ray with ``workers`` CPUs (0: one per core) bound to 127.0.0.1 and no
dashboard, and shuts it down at the end. A Ray already initialised in this
process (e.g. by a notebook) is used as is and left running.

Results stream back with ``ray.wait`` and go into the same store as the local
backend's; the tasks run the same :func:`~torchprobe.evaluation.evaluate.run_chunk`
with one torch thread, so rows are identical up to the timing fields. It
imports each chunk's plug-in modules (``torchprobe --import``) first: a .py path
travels as an absolute path, a module name must be importable on the worker (on
a local Ray the driver's current folder is on its ``sys.path``; on a cluster,
install the plug-in on every node).

Loopback binding: in Ray 2.x on Linux, ``ray.init(_node_ip_address="127.0.0.1")``
is not enough: ``resolve_ip_for_localhost`` replaces a loopback address by the
machine's outward IP, and the GCS, raylet and workers then listen on all
interfaces. Ray uses the loopback address only where
``ray_constants.ENABLE_RAY_CLUSTER`` is off (env
``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, read when Ray is imported), so a
local Ray is started with that switch off, and it is restored afterwards.
"""
from __future__ import annotations

import contextlib
import os
from typing import Any

from .config import EvalConfig
from .evaluate import Chunk, ChunkFailed, resolve_workers, run_chunk

_LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def _chunk_task(chunk: Chunk) -> list[dict]:
    """Body of the Ray task: one torch thread (Ray also sets OMP_NUM_THREADS to
    the task's num_cpus), then the chunk."""
    import torch

    torch.set_num_threads(1)
    return run_chunk(chunk)


def _import_ray():
    try:
        import ray
    except ImportError:
        from ..config import ConfigError

        raise ConfigError("config.backend: 'ray' needs Ray: pip install 'torchprobe[ray]' "
                          "(or use backend: local)") from None
    return ray


@contextlib.contextmanager
def _loopback_only():
    """Ray's "no cluster" switch on while a local Ray starts (see the module docstring)."""
    old_env = os.environ.get(_LOOPBACK_ENV)
    os.environ[_LOOPBACK_ENV] = "0"  # inherited by the GCS / raylet / worker processes
    ray = _import_ray()
    from ray._private import ray_constants

    old_flag = ray_constants.ENABLE_RAY_CLUSTER
    ray_constants.ENABLE_RAY_CLUSTER = False  # Ray may have been imported before the env was set
    try:
        yield ray
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = old_flag
        if old_env is None:
            os.environ.pop(_LOOPBACK_ENV, None)
        else:
            os.environ[_LOOPBACK_ENV] = old_env


def start_local_ray(num_cpus: int, **kwargs: Any):
    """``ray.init`` of a private local Ray on 127.0.0.1 with ``num_cpus`` CPUs, no
    dashboard and quiet worker logs; returns the ``ray`` module. Used by the
    backend and by tests (call ``ray.shutdown()`` when done)."""
    with _loopback_only() as ray:
        ray.init(num_cpus=num_cpus, include_dashboard=False, _node_ip_address="127.0.0.1",
                 log_to_driver=False, configure_logging=False, **kwargs)
    return ray


class RayBackend:
    """Chunks as ``@ray.remote(num_cpus=1)`` tasks; same interface as
    :class:`~torchprobe.evaluation.evaluate.PoolBackend` (submit / poll /
    in_flight / abort / close)."""

    def __init__(self, cfg: EvalConfig):
        ray = _import_ray()
        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            if cfg.ray_address:
                ray.init(address=cfg.ray_address, configure_logging=False)
            else:
                start_local_ray(resolve_workers(cfg.workers))
            self._started = True
        cpus = int(ray.cluster_resources().get("CPU", 1))
        # in flight: a task per CPU we may use, plus one queued so no CPU waits on us
        self.limit = (cfg.workers if cfg.workers > 0 else cpus) + 1
        self._task = ray.remote(num_cpus=1, max_retries=0)(_chunk_task)
        self._refs: dict[Any, Chunk] = {}

    def submit(self, chunk: Chunk) -> None:
        self._refs[self._task.remote(chunk)] = chunk

    def poll(self, timeout: float) -> list[tuple[Chunk, list[dict]]]:
        if not self._refs:
            return []
        ready, _ = self._ray.wait(list(self._refs), num_returns=1, timeout=timeout)
        # take every finished one, not just the first, in one more non-blocking call
        if ready:
            ready, _ = self._ray.wait(list(self._refs), num_returns=len(self._refs), timeout=0)
        out = []
        for ref in ready:
            chunk = self._refs.pop(ref)
            try:
                out.append((chunk, self._ray.get(ref)))
            except Exception as e:  # RayTaskError wraps the worker's exception
                raise ChunkFailed(chunk, e) from e
        return out

    @property
    def in_flight(self) -> int:
        return len(self._refs)

    def abort(self) -> None:
        for ref in list(self._refs):
            with contextlib.suppress(Exception):
                self._ray.cancel(ref, force=True)
        self._refs.clear()
        self.close()

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()
            self._started = False
