"""``rnav view FLIGHT_DIR``: a saved flight record shown in rerun, with the entities of a live
view (:mod:`app.records.rerun_view`).

From the record: the world (``record.json``'s ``world_geometry``), the mission's waypoints,
the control steps (``flight.csv``, at ``viz.step_hz``), the NMPC's plans (kept every 0.1 s),
every frame's risk points and the risk memory they make (the runtime's own
:class:`~app.core.perception.ttc.RiskMemory`, fed the recorded points), and the events.

A record holds no camera images. For a simulated flight (its record has the world) they are
rendered again at ``viz.frame_hz`` from the recorded true pose, through the flight's own
sensor model, simulated network and perception settings: a re-rendering, not the frames the
flight saw (the sensor's noise is drawn again). A real flight's record has no world, so no images.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.core.perception.ttc import RiskMemory, closing_ttc
from app.core.types import RiskPoint, VehicleState
from app.mission import Mission
from app.records.events import Event, EventKind
from app.records.report import load_record
from app.records.view import FlightView
from app.settings import Settings

log = logging.getLogger(__name__)


@dataclass
class Replayed:
    """What :func:`replay` showed: control steps, plans, frames re-rendered, events."""

    steps: int
    plans: int
    frames: int
    events: int
    images: bool


def _row(cols: dict[str, np.ndarray], i: int) -> dict[str, Any]:
    return {k: v[i] for k, v in cols.items()}


def _state(row: dict[str, Any]) -> VehicleState:
    f = float
    return VehicleState(
        f(row["t_s"]),
        np.array([f(row["north_m"]), f(row["east_m"]), f(row["down_m"])]),
        np.array([f(row["vn_m_s"]), f(row["ve_m_s"]), f(row["vd_m_s"])]),
        np.array([f(row["qw"]), f(row["qx"]), f(row["qy"]), f(row["qz"])]),
        np.zeros(3),
    )


def _ttc(points: np.ndarray, st: VehicleState) -> np.ndarray:
    d = points - st.p_world_m
    return closing_ttc(d, np.sqrt((d * d).sum(axis=1)), st.v_world_m_s)[1]


class _Camera:
    """The flight's camera again: :class:`drivers.mock.camera.PoseCamera`'s capture (renderer,
    D435i model, simulated network, same seeds) and the perception pipeline."""

    def __init__(self, settings: Settings, geometry: dict[str, Any]) -> None:
        from app.flight.perceive import build_perception
        from drivers.mock.camera import PoseCamera
        from sitl.world import world_from_geometry

        # Never started: only its capture is used, so it needs no clock and no pose source.
        self.cam = PoseCamera(world_from_geometry("replay", geometry), settings, None, lambda: None)  # type: ignore[arg-type]
        self.perception = build_perception(settings, self.cam.intrinsics, settings.camera.camera_extrinsics())

    def show(self, view: FlightView, st: VehicleState) -> None:
        frame = self.cam._capture(st, 0)
        assert frame.truth_depth_m is not None
        rel = self.cam.depth_net.relative_depth(frame.truth_depth_m, st.t_s)
        res, dbg = self.perception.process(frame, st, rel, keep_maps=True)
        assert dbg is not None
        uv = np.array([p.pixel_uv for p in res.points], dtype=float).reshape(-1, 2)
        ttc = np.array([p.ttc_s for p in res.points], dtype=float)
        view.frame(st.t_s, frame.rgb, frame.depth_m, rel, dbg.completed_depth_m, dbg.ttc_s, uv, ttc)


def replay(folder: Path, view: FlightView, images: bool = True) -> Replayed:
    """Show the flight record in ``folder`` to ``view`` (see the module docstring); ``images``:
    render the camera images again where the record has the world."""
    from app.flight.build import build_memory

    cols, record, _summary = load_record(Path(folder))
    meta = record.get("meta", {})
    settings = Settings.model_validate(meta["settings"]) if "settings" in meta else Settings()
    geometry = meta.get("world_geometry")
    doc = meta.get("mission_doc")
    path = Mission.model_validate(doc).path_m() if doc else np.zeros((0, 3))
    view.world(geometry or {}, path)
    camera = _Camera(settings, geometry) if images and geometry is not None else None
    if camera is None:
        view.event(Event(0.0, EventKind.PREFLIGHT, "replay: no camera images (the record has no world)"))

    events = [Event.from_json(e) for e in record.get("events", [])]
    frames = sorted(record.get("risk_points", []), key=lambda f: f["t_s"])
    plans = record.get("plans", [])
    memory: RiskMemory = build_memory(settings)
    t = cols.get("t_s", np.zeros(0))
    ie = ip = ipl = 0
    n_steps = n_frames = 0
    plan: tuple[np.ndarray | None, np.ndarray | None] = (None, None)
    for i in range(len(t)):
        now = float(t[i])
        row = _row(cols, i)
        st = _state(row)
        while ie < len(events) and events[ie].t_s <= now:
            view.event(events[ie])
            ie += 1
        while ip < len(frames) and frames[ip]["t_s"] <= now:
            f = frames[ip]
            pts = np.array(f["points"], dtype=float).reshape(-1, 3)
            memory.add(f["t_s"], [RiskPoint(p, np.inf, (0, 0), np.nan) for p in pts])
            view.points(f["t_s"], pts, _ttc(pts, st), f["source"])
            ip += 1
        while ipl < len(plans) and plans[ipl]["t_s"] <= now:
            pl = plans[ipl]
            plan = (np.array(pl["predicted_m"], dtype=float), np.array(pl["reference_m"], dtype=float))
            ipl += 1
        if camera is not None and np.isfinite(st.p_world_m).all() and view.frame_due(now):
            camera.show(view, st)
            n_frames += 1
        if view.step_due(now):
            memory.current(now, st.p_world_m, st.v_world_m_s)  # forgets what the flight forgot
            view.step(
                now, row, None if plan is None else plan[0], None if plan is None else plan[1], memory.positions()
            )
            n_steps += 1
    for ev in events[ie:]:
        view.event(ev)
    return Replayed(n_steps, len(plans), n_frames, len(events), camera is not None)
