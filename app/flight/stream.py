"""The setpoint stream: the newest setpoint to the autopilot at a fixed rate, never a stale one."""

from __future__ import annotations

import math
from collections.abc import Callable

from app.core.types import Setpoint
from app.flight.control import ControlStep
from app.flight.faultlog import FaultLog
from app.flight.requests import Requests
from drivers.base import FlightController, FlightControllerError
from drivers.clock import Clock


class SetpointStream:
    """Sends the newest setpoint every ``1 / rate_hz`` s (absolute deadlines).

    A setpoint older than ``bridge_s`` (a slow control step, a late wake-up of the control
    loop) is bridged: the control step's newest plan, shifted to now, is sent instead, so one
    slow step is never an abort. One older than ``max_age_s`` is a sustained stall: the
    stream asks to stop commanding (the mission sequence then lands; MAVSDK would resend
    the last setpoint forever) and ends. It ends too when anyone asked to stop.
    ``send_t_s`` holds the time of every send in offboard (the gaps are measured from it).
    """

    def __init__(
        self,
        fc: FlightController,
        clock: Clock,
        req: Requests,
        faults: FaultLog,
        in_offboard: Callable[[], bool],
        rate_hz: float,
        bridge_s: float,
        max_age_s: float,
        send_t_s: list[float],
    ) -> None:
        self.fc, self.clock, self.req, self.faults, self.in_offboard = fc, clock, req, faults, in_offboard
        self.period_s, self.bridge_s, self.max_age_s = 1.0 / rate_hz, bridge_s, max_age_s
        self.send_t_s = send_t_s
        self.setpoint: Setpoint | None = None
        self.setpoint_t = -math.inf
        self.bridged_sends = 0
        self.ctl: ControlStep | None = None

    def publish(self, sp: Setpoint, t_s: float) -> None:
        """The control step's newest setpoint, computed at ``t_s``."""
        self.setpoint, self.setpoint_t = sp, t_s

    async def loop(self) -> None:
        t_next = self.clock.now()
        while True:
            t_next += self.period_s
            await self.clock.sleep_until(t_next)
            now = self.clock.now()
            if now - t_next > self.period_s:  # woke up late: no burst of catch-up sends
                t_next = now
            if self.req.stopping:
                return
            sp = self.setpoint
            if sp is None:
                continue
            age = now - self.setpoint_t
            if age > self.max_age_s:
                if self.in_offboard():
                    why = f"setpoint {1e3 * age:.0f} ms old"
                    self.req.stop(why)
                    self.faults.fault("setpoint_stale", why)
                    return
                continue
            if age > self.bridge_s and self.ctl is not None and self.ctl.bridgeable(self.setpoint_t):
                sp = self.ctl.bridge(now)
                self.bridged_sends += 1
            try:
                await self.fc.send(sp)
            except FlightControllerError as e:
                self.faults.fault("send_failed", str(e))
                continue
            if self.in_offboard():
                self.send_t_s.append(now)
