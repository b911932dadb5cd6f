"""asyncio helpers that behave the same on Python 3.10 to 3.13.

``asyncio.wait_for`` on Python <= 3.11 can swallow a cancellation when the awaited task
finishes at the same moment (CPython gh-86296), leaving a loop that was told to stop
running forever. :func:`wait_timeout` never does: a cancellation always propagates.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable
from typing import TypeVar

T = TypeVar("T")


class Timeout(Exception):
    """The awaited work did not finish in time (it has been cancelled)."""


async def wait_timeout(aw: Awaitable[T], timeout_s: float) -> T:
    """Await ``aw`` for at most ``timeout_s``; raises :class:`Timeout` (after cancelling it)."""
    task = asyncio.ensure_future(aw)
    try:
        done, _ = await asyncio.wait({task}, timeout=timeout_s)
    except BaseException:
        task.cancel()
        raise
    if not done:
        task.cancel()
        raise Timeout(f"not done within {timeout_s} s")
    return task.result()
