"""The flight's events: what happened, when, as typed values (``record.json``'s ``events``).

Every part of a flight reports through one sink (:class:`~app.records.record.FlightRecorder`),
with a kind from :class:`EventKind` and the structured fields of that kind; readers (the fault
bench's reaction times, the tests, the report) use the fields, never the human-readable
``detail``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Protocol


class EventKind(StrEnum):
    """What an event says; the fields it carries are listed with each."""

    MISSION = "mission"  #: the mission's state changed (``state``: the new one)
    ACTION = "action"  #: the supervisor's action changed (``action``: the new one; ``reasons``)
    FAULT = "fault"  #: a fault happened or started (``fault``: its kind)
    FAULT_END = "fault_end"  #: a lasting fault ended (``fault``)
    REPLAN = "replan"  #: the reference was replanned from where the vehicle is
    DETOUR = "detour"  #: the reference stepped aside of an obstacle that stopped the vehicle
    PREFLIGHT = "preflight"  #: a preflight check's finding
    HOVER_THRUST = "hover_thrust"  #: the hover thrust in use (``detail``: its value)
    THRUST_TO_WEIGHT = "thrust_to_weight"  #: the model's thrust-to-weight ratio, from the hover thrust
    OFFBOARD = "offboard"  #: rnav's setpoint stream took the vehicle
    SAFE_EXIT = "safe_exit"  #: how rnav left the vehicle at the end (landed, the autopilot's mode)
    ABORT = "abort"  #: the service aborted the flight
    INJECT = "inject"  #: a fault was injected (``fault``: its name; ``what``)
    INJECT_END = "inject_end"  #: an injected fault was reverted (``fault``)
    JIT = "jit"  #: a numba kernel compiled in the perception process after it was ready (``detail``)


@dataclass(frozen=True, slots=True)
class Event:
    """One event of a flight.

    ``t_s``: the flight's clock, s. ``detail``: for people. The other fields are set by the
    kinds that carry them (see :class:`EventKind`) and are ``None``/empty otherwise.
    """

    t_s: float
    kind: EventKind
    detail: str = ""
    fault: str | None = None
    action: str | None = None
    reasons: tuple[str, ...] = ()
    state: str | None = None
    what: str | None = None

    def to_json(self) -> dict[str, Any]:
        """The record's form: ``t_s``, ``kind``, ``detail`` and the fields that are set."""
        out: dict[str, Any] = {"t_s": round(self.t_s, 4), "kind": self.kind.value, "detail": self.detail}
        for name in ("fault", "action", "state", "what"):
            if (v := getattr(self, name)) is not None:
                out[name] = v
        if self.reasons:
            out["reasons"] = list(self.reasons)
        return out

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> Event:
        """The inverse of :meth:`to_json` (a saved record's events)."""
        return cls(
            float(doc["t_s"]),
            EventKind(doc["kind"]),
            doc.get("detail", ""),
            doc.get("fault"),
            doc.get("action"),
            tuple(doc.get("reasons", ())),
            doc.get("state"),
            doc.get("what"),
        )


class EventSink(Protocol):
    """Where a part of the flight reports its events (the flight recorder's :meth:`event`)."""

    def __call__(self, t_s: float, kind: EventKind, detail: str = "", **fields: Any) -> None: ...
