"""The flight's fault lines: one per fault kind in the outcome, every occurrence in the record."""

from __future__ import annotations

import logging
from collections.abc import Callable

from app.records.events import EventKind, EventSink

log = logging.getLogger("app.flight.runtime")


class FaultLog:
    """Where every part of a flight reports its faults.

    ``faults`` (shared with the outcome) lists each kind once, in order of first occurrence;
    ``event(t_s, kind, detail, **fields)`` writes the flight record's lines.
    """

    def __init__(self, faults: list[str], event: EventSink, now: Callable[[], float]) -> None:
        self.faults, self.event, self.now = faults, event, now
        self._active: set[str] = set()

    def fault(self, kind: str, detail: str) -> None:
        """A fault of ``kind`` happened now."""
        if kind not in self.faults:
            self.faults.append(kind)
        log.warning("fault %s: %s", kind, detail)
        self.event(self.now(), EventKind.FAULT, detail, fault=kind)

    def episode(self, kind: str, active: bool, detail: str = "") -> None:
        """A fault that lasts (per frame, per step): one fault line when it starts, one when it ends."""
        if active and kind not in self._active:
            self._active.add(kind)
            self.fault(kind, detail)
        elif not active and kind in self._active:
            self._active.discard(kind)
            log.info("fault %s cleared", kind)
            self.event(self.now(), EventKind.FAULT_END, kind, fault=kind)
