"""Where an experiment's independent jobs run: in this process, a local process pool, or Ray.

Every experiment (``features``, ``offline``, ``online``) hands its jobs (module-level functions
and picklable arguments, each deterministic from its seeds) to an :class:`Executor` made by
:func:`make_executor`:

* ``local`` (default): ``workers`` spawned processes of this machine (one torch thread each);
  with ``workers == 1`` the jobs run in this process, one after another.
* ``ray``: tasks of a Ray cluster (``pip install "ferl[ray]"``). ``address=None`` starts a local
  Ray instance with ``workers`` CPUs; ``address="auto"`` or ``"ray://host:10001"`` joins an existing
  cluster, whose nodes need the same ``ferl`` installed (or a ``runtime_env``; see
  docs/architecture.md). Ray schedules the tasks; we only submit them and collect results.

Results do not depend on the executor: a job's output is a function of its arguments only (the
test in tests/experiments/test_executor.py runs an experiment both ways and compares).

A ``context`` (e.g. trace pools and the config, large and shared by every job) is sent once per
worker: ``make_executor(..., init=(fn, args))`` calls ``fn(*args)`` in each worker process before
its first job (Ray: the arguments go to the object store once, and each worker process calls
``fn`` the first time it sees them).
"""

from __future__ import annotations

import argparse
import builtins
import multiprocessing as mp
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator, Sequence

import torch

EXECUTORS = ("local", "ray")


@dataclass(frozen=True)
class ExecutorConfig:
    """Where jobs run (not part of an experiment's results: every executor gives the same ones)."""

    kind: str = "local"
    """``local`` (process pool of this machine) or ``ray``."""
    workers: int = 2
    """Local worker processes (1: run in this process); Ray: CPUs of a local instance started here."""
    address: str | None = None
    """Ray only: the cluster to join (``auto``, ``ray://host:10001``); None starts a local instance."""

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise ValueError(f"executor: expected one of {EXECUTORS}, got {self.kind!r}")
        if not isinstance(self.workers, int) or self.workers < 1:
            raise ValueError(f"workers: expected a positive integer, got {self.workers!r}")
        if self.address is not None and self.kind != "ray":
            raise ValueError(f"address: only for --executor ray, got {self.address!r} with {self.kind!r}")

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "workers": self.workers, "address": self.address}


class Executor:
    """Submit jobs, collect results. Use as a context manager (shuts the workers down)."""

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        raise NotImplementedError

    def as_completed(self, futures: Iterable[Future]) -> Iterator[Future]:
        return as_completed(list(futures))

    def map(self, fn: Callable[..., Any], items: Sequence[Any]) -> list[Any]:
        """``[fn(x) for x in items]``, the calls spread over the workers; results in order."""
        return [f.result() for f in [self.submit(fn, x) for x in items]]

    def shutdown(self, cancel: bool = False) -> None:
        pass

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.shutdown(cancel=exc_type is not None)


def _worker_setup(init: tuple[Callable[..., Any], tuple] | None) -> None:
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    if init is not None:
        init[0](*init[1])


class SerialExecutor(Executor):
    """Jobs run in this process when submitted (``workers == 1``)."""

    def __init__(self, init: tuple[Callable[..., Any], tuple] | None = None) -> None:
        if init is not None:
            init[0](*init[1])

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        fut: Future = Future()
        try:
            fut.set_result(fn(*args))
        except BaseException as exc:  # noqa: BLE001 - raised by .result(), as a pool would
            fut.set_exception(exc)
        return fut


class LocalExecutor(Executor):
    """A spawned process pool of this machine (one torch thread per worker)."""

    def __init__(self, workers: int, init: tuple[Callable[..., Any], tuple] | None = None) -> None:
        self.pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_worker_setup,
                                        initargs=(init,))

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        return self.pool.submit(fn, *args)

    def shutdown(self, cancel: bool = False) -> None:
        self.pool.shutdown(wait=not cancel, cancel_futures=cancel)


_RAY_CONTEXTS: set[str] = set()
"""Per Ray worker process: the contexts whose ``init`` already ran there."""


def _ray_call(key: str | None, init: tuple[Callable[..., Any], tuple] | None, fn: Callable[..., Any], args: tuple) -> Any:
    if key is not None and key not in _RAY_CONTEXTS:
        _worker_setup(init)
        _RAY_CONTEXTS.add(key)
    elif key is None and "" not in _RAY_CONTEXTS:
        _worker_setup(None)
        _RAY_CONTEXTS.add("")
    return fn(*args)


class _RayFuture(Future):
    """A Future of a Ray ObjectRef: ``result()`` waits for the task (``ray.get``)."""

    def __init__(self, ref: Any, ray: Any) -> None:
        super().__init__()
        self.ref, self._ray = ref, ray

    def resolve(self) -> None:
        if self.done():
            return
        try:
            self.set_result(self._ray.get(self.ref))
        except self._ray.exceptions.RayTaskError as exc:
            self.set_exception(exc.as_instanceof_cause())
        except BaseException as exc:  # noqa: BLE001 - e.g. a lost worker: raised by .result()
            self.set_exception(exc)

    def result(self, timeout: float | None = None) -> Any:
        self.resolve()
        return super().result(timeout)


class RayExecutor(Executor):
    """Tasks of a Ray cluster: local (``address=None``, ``workers`` CPUs) or an existing one."""

    def __init__(self, workers: int, address: str | None, init: tuple[Callable[..., Any], tuple] | None = None) -> None:
        try:
            import ray
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise ValueError('executor: "ray" needs Ray: pip install "ferl[ray]"') from exc
        self.ray = ray
        self.started = False
        self._print = builtins.print  # ray.init replaces builtins.print process-wide; shutdown puts it back
        if not ray.is_initialized():
            if address is None:
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
            self.started = True
        self.remote = ray.remote(num_cpus=1)(_ray_call)
        self.key = None
        self.init_ref = None
        if init is not None:
            import uuid

            self.key = uuid.uuid4().hex
            self.init_ref = ray.put(init)

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        return _RayFuture(self.remote.remote(self.key, self.init_ref, fn, args), self.ray)

    def as_completed(self, futures: Iterable[Future]) -> Iterator[Future]:
        pending = {f.ref: f for f in futures}
        while pending:
            done, _ = self.ray.wait(list(pending), num_returns=1)
            for ref in done:
                fut = pending.pop(ref)
                fut.resolve()
                yield fut

    def shutdown(self, cancel: bool = False) -> None:
        if self.started:
            self.ray.shutdown()
            builtins.print = self._print


def make_executor(config: ExecutorConfig, init: tuple[Callable[..., Any], tuple] | None = None) -> Executor:
    """The executor of ``config``; ``init = (fn, args)`` runs in every worker before its first job."""
    if config.kind == "ray":
        return RayExecutor(config.workers, config.address, init)
    if config.workers == 1:
        return SerialExecutor(init)
    return LocalExecutor(config.workers, init)


def add_executor_options(p: argparse.ArgumentParser) -> None:
    """``--executor {local,ray}`` and ``--address`` of every experiment (``--jobs`` is each one's own)."""
    p.add_argument("--executor", choices=EXECUTORS, default="local",
                   help="where the independent jobs run: local processes (default) or Ray (pip install 'ferl[ray]')")
    p.add_argument("--address", default=None,
                   help="with --executor ray: the cluster to join (auto, ray://HOST:10001); default: a local Ray instance "
                        "with --jobs CPUs")


def executor_from_args(args: argparse.Namespace, workers: int) -> ExecutorConfig:
    """The :class:`ExecutorConfig` of the parsed options; ``workers``: the experiment's --jobs (or default)."""
    return ExecutorConfig(kind=getattr(args, "executor", None) or "local", workers=workers,
                          address=getattr(args, "address", None))
