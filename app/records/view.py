"""What a flight shows to a viewer while it flies (or a recorded flight, replayed).

The runtime calls a :class:`FlightView` from its perception loops and its control loop;
:mod:`app.records.rerun_view` is the rerun implementation. A view must never block or slow
the control loop: it decimates (``frame_due`` / ``step_due`` are cheap questions asked
first) and does its work elsewhere. No view: the runtime passes ``None``.

Frames: the mission frame (NED, metres, origin at the take-off point); times: the flight's
clock, s.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from app.records.events import Event


class FlightView(Protocol):
    def world(self, geometry: dict[str, Any], path_m: np.ndarray) -> None:
        """Once, before the flight: the obstacles (``record.json``'s ``world_geometry``: cylinders
        (n, 5), boxes (n, 8), spheres (n, 4); empty on a real drone) and the mission's
        waypoints ``path_m`` (n, 3)."""

    def frame_due(self, t_s: float) -> bool:
        """Whether a camera frame taken at ``t_s`` is to be shown (decimation)."""

    def frame(
        self,
        t_s: float,
        rgb: np.ndarray | None,
        depth_m: np.ndarray,
        rel_depth: np.ndarray | None,
        completed_m: np.ndarray | None,
        ttc_s: np.ndarray | None,
        pixels_uv: np.ndarray,
        points_ttc_s: np.ndarray,
    ) -> None:
        """One frame's images: RGB (H, W, 3) uint8, sensed depth (H, W) m (0: none), the
        network's relative depth (H, W), the completed depth (H, W) m (inf: nothing), the TTC
        map (H, W) s, and the selected points' pixels (n, 2) (u, v) with their TTCs (n,) s."""

    def points(self, t_s: float, points_m: np.ndarray, ttc_s: np.ndarray, source: str) -> None:
        """The risk points (n, 3) one frame selected (``source``: raw or completed), TTCs (n,) s."""

    def step_due(self, t_s: float) -> bool:
        """Whether the control step at ``t_s`` is to be shown (decimation)."""

    def step(
        self,
        t_s: float,
        row: dict[str, Any],
        plan_m: np.ndarray | None,
        ref_m: np.ndarray | None,
        memory_m: np.ndarray,
    ) -> None:
        """One control step: its ``flight.csv`` row (:func:`app.records.record.control_row`), the
        NMPC's predicted positions (N+1, 3) and the reference's over the horizon (N, 3) (None:
        no plan), and every point in the risk memory (n, 3)."""

    def event(self, ev: Event) -> None:
        """A flight-record event."""

    def close(self) -> None:
        """End of the flight: everything queued is written (or, past a deadline, dropped)."""
