"""Executors: run a pure function over many specs serially, on a process pool or on Ray.

Every executor yields ``(index, result)`` pairs as runs finish (not in order), so
the caller can save each result at once. Results depend only on the spec, so all
executors give identical numbers.

Every executor is also a context manager. Inside ``with`` the process executor keeps
one pool of workers for every ``map`` (the workers' imports, compiled kernels and
memoised plant responses then serve study after study); outside, each ``map`` starts
and ends its own pool.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, TypeVar

from plant.errors import ConfigError
from studies.interrupts import ignore_interrupts

__all__ = ["EXECUTORS", "make_executor"]

S = TypeVar("S")
R = TypeVar("R")
EXECUTORS = ("local", "process", "ray")


def _single_threaded(fn: Callable[[S], R], spec: S) -> R:
    """``fn(spec)`` with numba's parallel kernels on one thread.

    Pool workers already occupy the cores; a model that spread its batches over
    all of them in every worker would oversubscribe the machine. Results do not
    depend on the thread count.
    """
    import numba

    numba.set_num_threads(1)
    return fn(spec)


class _NoPool:
    """The context manager of an executor that keeps no pool of its own."""

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


class LocalExecutor(_NoPool):
    """Serial, in this process."""

    name = "local"

    def map(self, fn: Callable[[S], R], specs: Sequence[S]) -> Iterator[tuple[int, R]]:
        """Yield ``(index, fn(spec))`` in order."""
        for i, spec in enumerate(specs):
            yield i, fn(spec)


class ProcessExecutor:
    """A pool of worker processes (spawned, so no state leaks from the parent).

    Each run is single-threaded (see :func:`_single_threaded`): the pool supplies
    the parallelism.
    """

    name = "process"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = workers or os.cpu_count() or 1
        self._pool: ProcessPoolExecutor | None = None

    def _new_pool(self) -> ProcessPoolExecutor:
        ctx = multiprocessing.get_context("spawn")
        return ProcessPoolExecutor(
            max_workers=self.workers, mp_context=ctx, initializer=ignore_interrupts
        )

    def __enter__(self) -> ProcessExecutor:
        """Keep one pool for every ``map`` until the ``with`` block ends."""
        if self._pool is None:
            self._pool = self._new_pool()
        return self

    def __exit__(self, *exc: object) -> None:
        """Shut the pool down, after the runs that are running."""
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    def map(self, fn: Callable[[S], R], specs: Sequence[S]) -> Iterator[tuple[int, R]]:
        """Yield ``(index, fn(spec))`` as runs finish; at most 2 x workers in flight.

        Closing the iterator early (the caller was interrupted) cancels the runs
        not yet started and waits for the ones running; workers ignore SIGINT.
        """
        if self._pool is not None:
            yield from self._map(self._pool, fn, specs)
            return
        with self._new_pool() as pool:
            yield from self._map(pool, fn, specs)

    def _map(
        self, pool: ProcessPoolExecutor, fn: Callable[[S], R], specs: Sequence[S]
    ) -> Iterator[tuple[int, R]]:
        pending: dict[Any, int] = {}
        queue = iter(enumerate(specs))
        try:
            for i, spec in queue:
                pending[pool.submit(_single_threaded, fn, spec)] = i
                if len(pending) >= 2 * self.workers:
                    break
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    i = pending.pop(fut)
                    yield i, fut.result()
                    nxt = next(queue, None)
                    if nxt is not None:
                        pending[pool.submit(_single_threaded, fn, nxt[1])] = nxt[0]
        finally:
            for fut in pending:
                fut.cancel()
            if self._pool is pool:  # a kept pool: wait for the runs still running
                wait(pending)


class RayExecutor(_NoPool):
    """Ray tasks on a cluster (``address``) or on a local one started here (one thread each)."""

    name = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None) -> None:
        try:
            import ray
        except ImportError:
            raise ConfigError("the ray executor needs ray: pip install 'necrotherm[ray]'") from None
        self._ray = ray
        if not ray.is_initialized():
            if address:
                ray.init(address=address, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(
                    num_cpus=workers or os.cpu_count(), include_dashboard=False, log_to_driver=False
                )

    def map(self, fn: Callable[[S], R], specs: Sequence[S]) -> Iterator[tuple[int, R]]:
        """Yield ``(index, fn(spec))`` as tasks finish."""
        ray = self._ray
        remote = ray.remote(_single_threaded)
        refs = {remote.remote(fn, spec): i for i, spec in enumerate(specs)}
        try:
            while refs:
                done, _ = ray.wait(list(refs), num_returns=1)
                for ref in done:
                    yield refs.pop(ref), ray.get(ref)
        finally:  # closed early (interrupted): do not leave tasks running on the cluster
            for ref in refs:
                ray.cancel(ref)


def make_executor(name: str, workers: int | None = None, address: str | None = None) -> Any:
    """Build an executor by name (``local``, ``process``, ``ray``)."""
    if workers is not None and workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    if name == "local":
        return LocalExecutor()
    if name == "process":
        return ProcessExecutor(workers)
    if name == "ray":
        return RayExecutor(workers, address)
    raise ConfigError(f"unknown executor {name!r}; choose from {', '.join(EXECUTORS)}")
