"""Where the mission is, shared by the loops of one flight."""

from __future__ import annotations

from dataclasses import dataclass

from app.mission import MissionState


@dataclass
class Phase:
    """The mission state (set by the mission sequence) and whether rnav holds offboard
    (it started offboard and has not handed the vehicle back)."""

    state: MissionState = MissionState.IDLE
    in_offboard: bool = False

    @property
    def commanding(self) -> bool:
        """rnav commands the vehicle, or is about to (its setpoints precede the switch)."""
        return self.in_offboard or self.state == MissionState.STARTING_OFFBOARD

    @property
    def following(self) -> bool:
        """The mission is in flight: the reference follows the trajectory."""
        return self.state == MissionState.FLYING
