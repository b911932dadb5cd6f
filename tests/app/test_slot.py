"""The newest-only slot between a device and its consumers: no queue, no growing latency."""

from __future__ import annotations

import asyncio

from drivers.slot import LatestSlot


def test_a_consumer_gets_the_newest_item_and_replaced_ones_are_counted() -> None:
    async def main() -> None:
        slot: LatestSlot[int] = LatestSlot()
        assert await slot.wait_newer(0, 0.01) is None  # nothing yet: the timeout
        slot.put(1)
        slot.put(2)  # 1 was never taken
        assert slot.dropped == 1
        assert await slot.wait_newer(0, 0.01) == 2
        assert await slot.wait_newer(slot.seq, 0.01) is None  # nothing newer than what was taken

    asyncio.run(main())


def test_a_waiter_wakes_on_the_next_put() -> None:
    async def main() -> None:
        slot: LatestSlot[str] = LatestSlot()
        waiter = asyncio.create_task(slot.wait_newer(0, 1.0))
        await asyncio.sleep(0)
        slot.put("frame")
        assert await waiter == "frame"

    asyncio.run(main())
