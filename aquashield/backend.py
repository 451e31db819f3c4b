"""Execution backends: where the independent tasks of a job run.

Three jobs split into independent tasks: the training sweep (one task per algorithm and
seed), the population evaluation (individuals), and the verifier (batches of sub-boxes).
Each asks its :class:`Backend` for a :class:`concurrent.futures.Executor` and submits the
same tasks in the same order whatever the backend, so results do not depend on it:

* ``local`` (the default): worker processes on this machine;
* ``ray``: tasks on a Ray cluster (the optional extra ``aquashield[distributed]``;
  :mod:`aquashield.distributed`). A task whose worker dies is retried by Ray.

This module imports neither Ray nor torch, so the core and the runtime stay free of both.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass

KINDS = ("local", "ray")


class BackendError(RuntimeError):
    """A backend that cannot run the job (Ray missing, cluster unreachable); names the fix."""


@dataclass(frozen=True)
class Backend:
    kind: str = "local"
    """``local`` (processes on this machine) or ``ray``."""
    address: str | None = None
    """Ray cluster to join (``auto``, ``HOST:PORT`` or ``ray://HOST:PORT``); None starts a
    local Ray instance. Only with ``kind='ray'``."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"backend {self.kind!r} is not one of {', '.join(KINDS)}; "
                             "use local (this machine) or ray (a Ray cluster)")
        if self.address is not None and self.kind != "ray":
            raise ValueError(f"a Ray address ({self.address!r}) needs the ray backend; pass --backend ray")

    @property
    def is_ray(self) -> bool:
        return self.kind == "ray"

    def executor(self, workers: int, initializer: Callable[..., None] | None = None, initargs: tuple = (),
                 fork: bool = False) -> Executor:
        """An executor for tasks of this backend.

        ``workers``: local worker processes (Ray schedules on the cluster's CPUs); ``initializer
        (*initargs)`` runs once in each worker process before its first task; ``fork``:
        local workers are forked (they inherit the parent's imports, e.g. torch).
        """
        if workers < 1:
            raise ValueError(f"workers={workers} must be at least 1")
        if self.is_ray:
            from aquashield.distributed import RayExecutor

            return RayExecutor(initializer, initargs, self.address)
        return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork") if fork else None,
                                   initializer=_local_worker_start, initargs=(initializer, initargs))

    def cli_args(self) -> list[str]:
        """The command-line options that select this backend."""
        args = ["--backend", self.kind]
        if self.address is not None:
            args += ["--ray-address", self.address]
        return args


LOCAL = Backend()


def _local_worker_start(initializer: Callable[..., None] | None, initargs: tuple) -> None:
    """First call in each local worker process: one BLAS/OpenMP thread, since the workers
    are the parallelism. A forked worker inherits the parent's thread pools, which an
    environment variable set now no longer changes; without this limit two workers with two
    OpenBLAS threads each made the verifier 2.7 times slower on 2 cores (Ray's workers start
    with OMP_NUM_THREADS=1)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    if initializer is not None:
        initializer(*initargs)
