"""The runtime's clock: wall-clock or simulated lock-step, behind one interface.

Every loop in :mod:`app.runtime` sleeps to absolute deadlines on ``loop.time()``. For a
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
import selectors
import time
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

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


class Clock:
    """Time and sleeping for the runtime (wraps the running loop's clock).

    Parameters
    ----------
    lockstep : True when running on :class:`VirtualTimeLoop`.
    """

    def __init__(self, lockstep: bool = False) -> None:
        self.lockstep = lockstep
        self._wall0 = time.perf_counter()

    def now(self) -> float:
        """Seconds on the runtime clock (monotonic, or simulated)."""
        return asyncio.get_running_loop().time()

    async def sleep_until(self, t_s: float) -> None:
        """Sleep to an absolute deadline (returns at once if it has passed)."""
        dt = t_s - self.now()
        await asyncio.sleep(max(dt, 0.0))

    async def sleep(self, dt_s: float) -> None:
        await asyncio.sleep(max(dt_s, 0.0))

    async def offload(self, fn: Callable[..., T], *args: Any, sim_latency_s: float = 0.0) -> T:
        """Run ``fn(*args)`` off the event loop (thread) or, lock-step, inline plus a modelled latency."""
        if self.lockstep:
            out = fn(*args)
            if sim_latency_s > 0:
                await asyncio.sleep(sim_latency_s)
            return out
        return await asyncio.to_thread(fn, *args)

    def wall_elapsed_s(self) -> float:
        return time.perf_counter() - self._wall0


def run(main: Callable[[Clock], Coroutine[Any, Any, T]], lockstep: bool) -> T:
    """Run ``main(clock)`` to completion on a fresh loop of the right kind."""
    loop: asyncio.AbstractEventLoop = VirtualTimeLoop() if lockstep else asyncio.new_event_loop()
    try:
        asyncio.set_event_loop(loop)
        return loop.run_until_complete(main(Clock(lockstep)))
    finally:
        try:
            loop.run_until_complete(loop.shutdown_asyncgens())
        finally:
            asyncio.set_event_loop(None)
            loop.close()
