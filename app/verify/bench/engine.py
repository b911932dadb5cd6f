"""Where the benchmarks' independent flights run: a local process pool, or Ray.

``engine="local"`` (the default): spawned worker processes on this machine, one core each
(:func:`_worker_init`), or the calling process for one worker.
``engine="ray"``: one Ray actor per CPU of the cluster (``address``: join a running one,
``ray start --head`` on one machine and ``ray start --address HEAD:6379`` on the others;
without it a local one of ``workers`` CPUs, shut down afterwards). An actor is a long-lived
process, so whatever a worker caches (the NMPC built once per settings) is built once per
actor, not per flight. Every machine of the cluster needs rnav installed as on this one
(the same version; flights are run by reference to rnav's own functions).

Results come back as each flight ends (not in submission order), so the callers write each
to their resumable log at once. A flight is a pure function of its spec (lock-step), so the
engine and the worker count change nothing but the wall time.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import socket
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

ENGINES = ("local", "ray")


def _worker_init(counter: Any) -> None:
    """A local worker: one core (the solve times are per core), one thread per library; it
    ends with its parent (:func:`drivers.clock.exit_with_parent`)."""
    from drivers.clock import exit_with_parent

    exit_with_parent()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with counter.get_lock():
        i = counter.value
        counter.value += 1
    try:
        cores = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cores[i % len(cores)]})
    except (AttributeError, OSError):
        pass
    logging.disable(logging.WARNING)


def check_engine(engine: str, address: str | None, timeout_s: float = 5.0) -> None:
    """Refuses, before anything flies, an unknown engine, an address without Ray, Ray not
    installed, and a cluster address nobody answers at (``ray.init`` would wait minutes)."""
    if engine not in ENGINES:
        raise SystemExit(f"--engine {engine!r}: expected one of {', '.join(ENGINES)}")
    if engine != "ray":
        if address is not None:
            raise SystemExit("--address is for --engine ray")
        return
    try:
        import ray  # noqa: F401
    except ImportError:
        raise SystemExit("--engine ray needs Ray: pip install -e '.[ray]'") from None
    if address is None or address == "auto":
        return
    host, _, port = address.split("://")[-1].rpartition(":")
    if not host or not port.isdigit():
        raise SystemExit(f"--address {address!r}: expected HOST:PORT (the head's, e.g. 10.0.0.5:6379) or auto")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise SystemExit(
            f"--address {address!r}: no Ray cluster answers there ({e}); start one with ray start --head"
        ) from None


def map_unordered(
    fn: Callable[..., Any],
    jobs: Sequence[tuple[Any, ...]],
    workers: int,
    engine: str = "local",
    address: str | None = None,
) -> Iterator[tuple[int, Any]]:
    """Yields ``(i, fn(*jobs[i]))`` for every job as it finishes. ``fn`` must be a module-level
    function of rnav's (it is sent by reference) and its results picklable."""
    check_engine(engine, address)
    if engine == "ray":
        yield from _ray_map(fn, jobs, workers, address)
        return
    if workers <= 1:
        for i, job in enumerate(jobs):
            yield i, fn(*job)
        return
    counter = mp.get_context("spawn").Value("i", 0)
    with ProcessPoolExecutor(
        workers, mp_context=mp.get_context("spawn"), initializer=_worker_init, initargs=(counter,)
    ) as ex:
        futs = {ex.submit(fn, *job): i for i, job in enumerate(jobs)}
        for fut in as_completed(futs):
            yield futs[fut], fut.result()


class _RayWorker:
    """One Ray actor: a process that flies one job at a time (one CPU), keeping its caches."""

    def __init__(self) -> None:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        logging.disable(logging.WARNING)

    def run(self, i: int, fn: Callable[..., Any], job: tuple[Any, ...]) -> tuple[int, Any]:
        return i, fn(*job)


def _ray_map(
    fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], workers: int, address: str | None
) -> Iterator[tuple[int, Any]]:
    import ray
    from ray.util import ActorPool

    if not jobs:
        return
    started = not ray.is_initialized()
    if started:
        opts: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
        if address is None:
            # A local cluster of this machine's share: its object store small (results are
            # small dicts), no dashboard.
            opts |= {"num_cpus": max(1, workers), "object_store_memory": 256 * 1024**2}
        ray.init(address=address, **opts)
    try:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        n = max(1, min(len(jobs), cpus if address is not None else max(1, workers)))
        actor = ray.remote(num_cpus=1)(_RayWorker)
        pool = ActorPool([actor.remote() for _ in range(n)])
        for i, job in enumerate(jobs):
            pool.submit(lambda a, v: a.run.remote(*v), (i, fn, job))
        while pool.has_next():
            yield pool.get_next_unordered()
    finally:
        if started:
            ray.shutdown()
