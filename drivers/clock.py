"""The runtime's clock: wall-clock or simulated lock-step, behind one interface.

Every loop in :mod:`app.flight.runtime` sleeps to absolute deadlines on ``loop.time()``. For a
lock-step simulation the event loop itself runs on virtual time
(:class:`VirtualTimeLoop`): when every task is waiting for a timer, time jumps to the
earliest deadline instead of blocking, so a flight runs as fast as the computation allows
and the same code paths run as on the drone. Heavy computation is offloaded with
:meth:`Clock.offload`: to a worker thread on wall-clock time (the event loop keeps
serving the setpoint stream meanwhile), inline on virtual time (deterministic), where a
modelled latency can be charged to the simulated clock.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import functools
import os
import selectors
import sys
import threading
import time
from collections.abc import Callable, Coroutine
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Literal, TypeVar

T = TypeVar("T")


class LockstepDeadlock(RuntimeError):
    """Every task of a lock-step simulation waits on something that is not a timer."""


def _describe_tasks() -> str:
    import io

    out = io.StringIO()
    for task in asyncio.all_tasks():
        out.write(f"--- {task.get_name()}\n")
        task.print_stack(limit=6, file=out)
    return "lock-step deadlock, no task waits on time:\n" + out.getvalue()


class _VirtualSelector(selectors.DefaultSelector):
    """A selector that advances virtual time instead of blocking on a timeout."""

    def __init__(self, loop: VirtualTimeLoop) -> None:
        super().__init__()
        self._vloop = loop

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        events = super().select(0)
        if events or timeout == 0:
            return events
        if timeout is None:
            # Nothing scheduled: only real I/O could wake us, and a lock-step simulation has
            # none. Waiting would hang forever, so report who is stuck instead.
            events = super().select(1.0)
            if events:
                return events
            raise LockstepDeadlock(_describe_tasks())
        self._vloop._advance(timeout)
        return []


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """An event loop whose ``time()`` is simulated and jumps to the next timer."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._vtime = start_s
        super().__init__(_VirtualSelector(self))

    def time(self) -> float:
        return self._vtime

    def _advance(self, dt: float) -> None:
        self._vtime += dt


Lane = Literal["control", "background", "overlap"]


def lower_thread_priority(nice: int) -> None:
    """Thread initializer: raise this thread's nice value (Linux schedules threads one by one)."""
    if nice > 0 and hasattr(os, "setpriority"):
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)


def exit_with_parent(poll_s: float = 0.5) -> None:
    """End this process soon after its parent is gone.

    A worker of the process pool outlives a parent killed by a signal (SIGTERM, SIGKILL: the
    pool's shutdown never runs) and flies on, unseen, holding a core: measured, two such
    workers flew for 50 min beside the next benchmark. A daemon thread polls the parent's pid
    every ``poll_s`` s and exits the process when it has changed (the orphan was re-parented).
    """
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


class Clock:
    """Time, sleeping and offloaded work for the runtime (wraps the running loop's clock).

    Parameters
    ----------
    lockstep : True when running on :class:`VirtualTimeLoop`.
    background_nice : on wall-clock time, the nice value of the threads that run the
        ``background`` lane (perception, the pose camera): the scheduler then gives the
        control step, the event loop (setpoint stream, telemetry) and the autopilot the cores
        first. 0 = same priority. Raising a thread's nice needs no privilege.

    Offloaded work runs in one of two lanes, each its own thread pool: ``control`` (one
    thread, the process's priority: the NMPC step) and ``background`` (two threads at
    ``background_nice``). A control step never queues behind a frame.
    """

    def __init__(self, lockstep: bool = False, background_nice: int = 0) -> None:
        self.lockstep = lockstep
        self.background_nice = background_nice
        self._wall0 = time.perf_counter()
        self._pools: dict[Lane, ThreadPoolExecutor] = {}

    def now(self) -> float:
        """Seconds on the runtime clock (monotonic, or simulated)."""
        return asyncio.get_running_loop().time()

    async def sleep_until(self, t_s: float) -> None:
        """Sleep to an absolute deadline (returns at once if it has passed)."""
        dt = t_s - self.now()
        await asyncio.sleep(max(dt, 0.0))

    async def sleep(self, dt_s: float) -> None:
        await asyncio.sleep(max(dt_s, 0.0))

    def _pool(self, lane: Lane) -> ThreadPoolExecutor:
        pool = self._pools.get(lane)
        if pool is None:
            if lane in ("control", "overlap"):
                pool = ThreadPoolExecutor(1, thread_name_prefix=f"rnav-{lane}")
            else:
                pool = ThreadPoolExecutor(
                    2,
                    thread_name_prefix="rnav-background",
                    initializer=lower_thread_priority,
                    initargs=(self.background_nice,),
                )
            self._pools[lane] = pool
        return pool

    async def offload(
        self,
        fn: Callable[..., T],
        *args: Any,
        sim_latency_s: float = 0.0,
        lane: Lane = "background",
        overlap: bool = False,
    ) -> T:
        """Run ``fn(*args)`` off the event loop (a thread of ``lane``) or, lock-step, inline plus
        a modelled latency (s).

        ``overlap`` (lock-step, with a latency): ``fn`` touches nothing that anything else in
        the flight reads or writes (its own state only), so it may run on a worker thread while
        the simulated latency passes and the other tasks run: the same result at the same
        simulated time, in less wall time where ``fn`` releases the GIL. One worker, so such
        calls run in the order made. An exception then surfaces at the end of the latency
        (inline: at its start).
        """
        if self.lockstep:
            if overlap and sim_latency_s > 0:
                job = self._pool("overlap").submit(fn, *args)
                await asyncio.sleep(sim_latency_s)
                return job.result()
            out = fn(*args)
            if sim_latency_s > 0:
                await asyncio.sleep(sim_latency_s)
            return out
        loop = asyncio.get_running_loop()
        ctx = contextvars.copy_context()
        return await loop.run_in_executor(self._pool(lane), functools.partial(ctx.run, fn, *args))

    def shutdown(self) -> None:
        """Stop the lanes' threads (after the loop has finished)."""
        for pool in self._pools.values():
            pool.shutdown(wait=False, cancel_futures=True)
        self._pools.clear()

    def wall_elapsed_s(self) -> float:
        return time.perf_counter() - self._wall0


def run(
    main: Callable[[Clock], Coroutine[Any, Any, T]],
    lockstep: bool,
    switch_interval_s: float | None = None,
    background_nice: int = 0,
) -> T:
    """Run ``main(clock)`` to completion on a fresh loop of the right kind.

    ``switch_interval_s``: on wall-clock time, Python's thread switch interval for the run
    (``sys.setswitchinterval``; restored after). A thread that wants the GIL waits up to this
    long for one running Python code to hand it over: the control step, offloaded to a
    worker thread beside perception and the pose camera, must not wait Python's default 5 ms.
    ``background_nice``: see :class:`Clock`.
    """
    loop: asyncio.AbstractEventLoop = VirtualTimeLoop() if lockstep else asyncio.new_event_loop()
    old_interval = sys.getswitchinterval()
    if not lockstep and switch_interval_s is not None:
        sys.setswitchinterval(switch_interval_s)
    try:
        asyncio.set_event_loop(loop)
        clock = Clock(lockstep, background_nice)
        try:
            return loop.run_until_complete(main(clock))
        finally:
            clock.shutdown()
    finally:
        try:
            loop.run_until_complete(loop.shutdown_asyncgens())
        finally:
            asyncio.set_event_loop(None)
            loop.close()
            sys.setswitchinterval(old_interval)
