"""One channel for the requests that change or end rnav's command: brake, land, stop.

Anyone may ask (the control step's supervisor, the mission sequence, the setpoint stream,
a benchmark, the service's abort); each kind keeps its first reason, and nothing is taken
back within a flight. The mission sequence reads the channel and acts (the most severe
first: stop, then land); the streamer sends nothing once a stop was asked for.
"""

from __future__ import annotations


class Requests:
    """What has been asked of this flight, with the first reason of each kind.

    ``stop``: stop commanding now (the streamer sends nothing more; the mission sequence
    then lands, or leaves the vehicle to a mode that is not rnav's). ``land``: hand over to
    the autopilot's landing. ``brake``: brake to a hover under the controller, the
    obstacles still constrained.
    """

    def __init__(self) -> None:
        self.stop_reason: str | None = None
        self.land_reason: str | None = None
        self.brake_reason: str | None = None

    def stop(self, reason: str) -> bool:
        """Ask to stop commanding; True if this is the first stop asked for."""
        if self.stop_reason is not None:
            return False
        self.stop_reason = reason
        return True

    def land(self, reason: str) -> bool:
        """Ask for the autopilot's landing; True if this is the first."""
        if self.land_reason is not None:
            return False
        self.land_reason = reason
        return True

    def brake(self, reason: str) -> bool:
        """Ask to brake to a hover; True if this is the first."""
        if self.brake_reason is not None:
            return False
        self.brake_reason = reason
        return True

    @property
    def stopping(self) -> bool:
        return self.stop_reason is not None

    @property
    def braking(self) -> bool:
        return self.brake_reason is not None
