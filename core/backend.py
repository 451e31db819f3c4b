"""Execution backends: where the independent tasks of a job run.

Three jobs split into independent tasks: the training sweep (one task per algorithm and
seed), the population evaluation (individuals), and the verifier (batches of sub-boxes).
Each asks its :class:`Backend` for a :class:`concurrent.futures.Executor` and submits the
same tasks in the same order whatever the backend, so results do not depend on it:

* ``local`` (the default): worker processes on this machine;
* ``ray``: tasks on a Ray cluster (the optional extra ``aquashield[distributed]``),
  through :class:`RayExecutor`. A task whose worker dies is retried by Ray.

Ray is imported only when the ray backend is asked for, and torch never.

The Ray executor
----------------
* Each submitted call is one Ray task (one CPU), named ``aquashield:FUNCTION`` (the worker's
  process title while it runs, ``ray::aquashield:FUNCTION``). A task whose worker process dies
  (killed, out of memory, node lost) is retried by Ray up to ``max_retries`` times; an
  exception raised by the task itself is not retried and reaches the caller.
* The executor's ``initializer(*initargs)`` (e.g. the verifier's network and property) is
  put once into Ray's object store and run once per worker process, before the first task
  of this executor that the process runs.
* Every submitted task goes to Ray at once and Ray schedules it on a free CPU; the
  caller's ``workers`` shapes the work (how many batches per round), not the concurrency.

Joining a cluster: ``address`` is passed to :func:`ray.init` (``auto`` for the cluster
this node belongs to, ``HOST:6379``, or ``ray://HOST:10001`` through Ray Client); None
starts a local instance with this machine's cores. Every node needs the same AquaShield
install, and jobs that write files (training runs) need their output folder on storage
that all nodes mount.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import socket
import threading
import uuid
from collections.abc import Callable
from concurrent.futures import CancelledError, Executor, Future, ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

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
    environment variable set now no longer changes, and two workers with two OpenBLAS threads
    each oversubscribe the cores (Ray's workers start with OMP_NUM_THREADS=1)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    if initializer is not None:
        initializer(*initargs)


# ------------------------------------------------------------------ Ray
MAX_RETRIES = 5
"""Ray retries of a task whose worker died."""

_ready: set[str] = set()
"""Initializers already run in this (worker) process."""
_remote_cache: dict[int, Any] = {}


def ensure_ray(address: str | None = None):
    """The :mod:`ray` module, connected to a cluster (``address``) or to a local instance."""
    try:
        import ray
    except ImportError:
        raise BackendError("the ray backend needs Ray: pip install 'aquashield[distributed]' "
                           "(or use --backend local)") from None
    if not ray.is_initialized():
        _check_reachable(address)
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no reports to Ray's servers unless asked for
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False,
                     configure_logging=True, logging_level="WARNING")
        except ConnectionError as e:
            raise _unreachable(address, e) from None
    return ray


def _check_reachable(address: str | None) -> None:
    """Fails fast on a HOST:PORT nobody listens on (``ray.init`` would retry for ever)."""
    if address is None or address in ("auto", "local") or "://" in address:
        return
    host, _, port = address.rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=5.0).close()
    except ValueError:
        raise BackendError(f"--ray-address {address!r} is not HOST:PORT (e.g. 10.0.0.5:6379), auto or "
                           "ray://HOST:10001") from None
    except OSError as e:
        raise _unreachable(address, e.strerror or e) from None


def _unreachable(address: str | None, why: object) -> BackendError:
    return BackendError(f"cannot reach the Ray cluster at {address!r} ({why}); start it with `ray start --head` "
                        "or check --ray-address")


def _call(init_key: str | None, init_box: list, fn: Callable, args: tuple, kwargs: dict) -> Any:
    """Body of every task: the executor's initializer once per process, then the call."""
    if init_key is not None and init_key not in _ready:
        import ray

        initializer, initargs = ray.get(init_box[0])
        initializer(*initargs)
        _ready.add(init_key)
    return fn(*args, **kwargs)


def _remote(ray, max_retries: int):
    key = max_retries
    if key not in _remote_cache:
        _remote_cache[key] = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(_call)
    return _remote_cache[key]


class _RayFuture(Future):
    """A future of one Ray task. :meth:`result` waits in :func:`ray.get`, so that a task
    waiting for its own sub-tasks lends its CPU to them (Ray releases a worker's resources
    only while it blocks in ``ray.get``/``ray.wait``)."""

    def __init__(self, ray, ref):
        super().__init__()
        self.set_running_or_notify_cancel()
        self._ray, self.ref = ray, ref
        ref.future().add_done_callback(self._copy)  # done() and callbacks without a waiter

    def _settle(self, value: Any = None, error: BaseException | None = None) -> None:
        with self._condition:
            if self.done():
                return
            if error is not None:
                self.set_exception(error)
            else:
                self.set_result(value)

    def _copy(self, inner: Future) -> None:
        if inner.cancelled():
            self._settle(error=CancelledError(f"Ray task {self.ref} was cancelled"))
        elif inner.exception() is not None:
            self._settle(error=self._unwrap(inner.exception()))
        else:
            self._settle(inner.result())

    def _unwrap(self, error: BaseException) -> BaseException:
        """The task's own exception (its message names the value and the fix) instead of
        Ray's wrapper, which carries the remote traceback in its text."""
        if isinstance(error, self._ray.exceptions.RayTaskError) and isinstance(error.cause, Exception):
            return error.cause
        return error

    def result(self, timeout: float | None = None) -> Any:
        if not self.done():
            try:
                value = self._ray.get(self.ref, timeout=timeout)
            except self._ray.exceptions.GetTimeoutError:
                raise TimeoutError(f"Ray task {self.ref} not done after {timeout} s") from None
            except Exception as e:
                self._settle(error=self._unwrap(e))
            else:
                self._settle(value)
        return super().result(0)


class RayExecutor(Executor):
    """Runs submitted calls as Ray tasks; see the module docstring. Every submitted task is
    handed to Ray at once: Ray's scheduler, not the executor, decides how many run."""

    def __init__(self, initializer: Callable[..., None] | None = None, initargs: tuple = (),
                 address: str | None = None, max_retries: int = MAX_RETRIES):
        self._ray = ensure_ray(address)
        self._task = _remote(self._ray, max_retries)
        self._lock = threading.Lock()
        self._pending: dict[Any, Future] = {}
        self._shutdown = False
        if initializer is None:
            self._init_key, self._init_box = None, []
        else:
            # In a list, so that Ray passes the reference instead of fetching it for every task.
            self._init_key = uuid.uuid4().hex
            self._init_box = [self._ray.put((initializer, initargs))]

    def submit(self, fn: Callable, /, *args: Any, **kwargs: Any) -> Future:
        if self._shutdown:
            raise RuntimeError("cannot submit to a RayExecutor after shutdown")
        name = f"aquashield:{getattr(fn, '__name__', 'task')}"  # the worker's process title is ray::NAME
        ref = self._task.options(name=name).remote(self._init_key, self._init_box, fn, args, kwargs)
        fut = _RayFuture(self._ray, ref)
        with self._lock:
            self._pending[ref] = fut
        fut.add_done_callback(lambda _, ref=ref: self._forget(ref))
        return fut

    def _forget(self, ref) -> None:
        with self._lock:
            self._pending.pop(ref, None)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._shutdown = True
        with self._lock:
            pending = list(self._pending.items())
        if cancel_futures:
            for ref, _ in pending:
                self._ray.cancel(ref)
        if wait:
            for _, fut in pending:
                with contextlib.suppress(Exception):  # cancelled or failed: the error is its caller's
                    fut.result()
