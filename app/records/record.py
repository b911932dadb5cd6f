"""Flight records: one row per control step, the risk points, the events, and the summary.

Every flight, real or simulated, writes a folder:

- ``flight.csv``: one row per control step (columns in :data:`COLUMNS`; the pose columns are
  the simulator's ground truth in simulation, the autopilot's estimate otherwise);
- ``record.json``: settings, mission, world, events and faults, risk points per frame,
  perception timings;
- ``summary.json``: the figures of the flight (see :func:`summarize`);
- ``report.png``: the plots (:mod:`app.records.report`).

Files are written to a temporary name and renamed, so a reader never sees half a file.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.records.events import Event, EventKind
from app.records.summary import FlightSummary, json_safe, stats

PLAN_PERIOD_S = 0.1  # the record keeps the NMPC's plan this often, s

COLUMNS = [
    "t_s",
    "north_m",
    "east_m",
    "down_m",
    "vn_m_s",
    "ve_m_s",
    "vd_m_s",
    "qw",
    "qx",
    "qy",
    "qz",
    "min_cbf",
    "min_ttc_s",
    "nu",
    "nmpc_ms",
    "nmpc_status",
    "qp_iter",
    "slack",
    "n_points",
    "action",
    "mission_state",
    "sp_roll_rate_rad_s",
    "sp_pitch_rate_rad_s",
    "sp_yaw_rate_rad_s",
    "sp_thrust",
    "hover_thrust",
    "dist_north_m_s2",
    "dist_east_m_s2",
    "dist_down_m_s2",
    "dist_drag_1_s",
    "ref_north_m",
    "ref_east_m",
    "ref_down_m",
    "est_north_m",
    "est_east_m",
    "est_down_m",
    "clearance_m",
]


def control_row(
    now_s: float,
    truth: Any,
    state: Any,
    report: Any,
    mission_state: str,
    r_safe_m: float,
    clearance_m: float | None,
) -> dict[str, Any]:
    """One ``flight.csv`` row of a control step.

    ``truth`` and ``state``: the simulator's true state (the estimate on a real drone) and
    the estimate, :class:`~app.core.types.VehicleState` (mission frame, NED); ``report``: the
    step's :class:`~app.flight.control.StepReport`; ``clearance_m``: the simulator's true
    centre-to-surface distance (None without a simulator).
    """
    pts, p_ref, res, sp = report.points_m, report.p_ref_m, report.result, report.command.setpoint
    min_cbf = math.nan
    if state is not None and len(pts):
        d2 = ((pts - state.p_world_m) ** 2).sum(axis=1)
        min_cbf = float(d2.min() - r_safe_m**2)
    p, v, q = truth.p_world_m, truth.v_world_m_s, truth.q_wxyz
    vals: dict[str, Any] = {
        "t_s": now_s,
        "north_m": p[0],
        "east_m": p[1],
        "down_m": p[2],
        "vn_m_s": v[0],
        "ve_m_s": v[1],
        "vd_m_s": v[2],
        "qw": q[0],
        "qx": q[1],
        "qy": q[2],
        "qz": q[3],
        "min_cbf": min_cbf,
        "min_ttc_s": report.min_ttc_s,
        "n_points": len(pts),
        "action": report.action.value,
        "mission_state": mission_state,
        "hover_thrust": report.hover_thrust,
        "dist_north_m_s2": report.disturbance.force_m_s2[0],
        "dist_east_m_s2": report.disturbance.force_m_s2[1],
        "dist_down_m_s2": report.disturbance.force_m_s2[2],
        "dist_drag_1_s": report.disturbance.drag_1_s,
        "ref_north_m": p_ref[0],
        "ref_east_m": p_ref[1],
        "ref_down_m": p_ref[2],
    }
    if state is not None:
        vals.update(est_north_m=state.p_world_m[0], est_east_m=state.p_world_m[1], est_down_m=state.p_world_m[2])
    if res is not None:
        vals.update(nu=res.nu, nmpc_ms=res.solve_ms, nmpc_status=res.status.name, qp_iter=res.qp_iter, slack=res.slack)
    else:
        vals.update(nmpc_status="none")
    if sp is not None and hasattr(sp, "thrust_norm"):
        vals["sp_thrust"] = sp.thrust_norm
        if hasattr(sp, "roll_rate_rad_s"):
            vals.update(
                sp_roll_rate_rad_s=sp.roll_rate_rad_s,
                sp_pitch_rate_rad_s=sp.pitch_rate_rad_s,
                sp_yaw_rate_rad_s=sp.yaw_rate_rad_s,
            )
    if clearance_m is not None:
        vals["clearance_m"] = clearance_m
    return vals


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    mode = "wb" if isinstance(data, bytes) else "w"
    with open(tmp, mode) as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


@dataclass
class FlightRecorder:
    """Collects a flight as it happens (appends only; cheap per control step)."""

    rows: list[list[Any]] = field(default_factory=list)
    risk_points: list[tuple[float, list[list[float]], str]] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    perception_ms: list[float] = field(default_factory=list)
    network_ms: list[float] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)
    # The NMPC's predicted and reference positions over the horizon, every PLAN_PERIOD_S:
    # (t_s, predicted (N+1, 3), reference (N, 3)), rounded to mm (``rnav view`` replays them).
    plans: list[tuple[float, list[list[float]], list[list[float]]]] = field(default_factory=list)
    # Called with every event as it is recorded (a live view).
    taps: list[Callable[[Event], None]] = field(default_factory=list)
    # Control steps with at least one moving risk point constrained (its velocity estimated).
    moving_steps: int = 0

    def row(self, **values: Any) -> None:
        self.rows.append([values.get(c, math.nan) for c in COLUMNS])

    def points(self, t_s: float, pts: np.ndarray, source: str) -> None:
        self.risk_points.append((t_s, np.round(pts, 3).tolist(), source))

    def plan(self, t_s: float, predicted_m: np.ndarray, reference_m: np.ndarray) -> None:
        """The NMPC's plan at ``t_s``: positions (N+1, 3) predicted and (N, 3) of the reference;
        kept every :data:`PLAN_PERIOD_S`."""
        if self.plans and t_s - self.plans[-1][0] < PLAN_PERIOD_S - 1e-9:
            return
        self.plans.append((t_s, np.round(predicted_m, 3).tolist(), np.round(reference_m, 3).tolist()))

    def event(self, t_s: float, kind: EventKind, detail: str = "", **fields: Any) -> None:
        """Record an event (an :class:`~app.records.events.EventSink`); ``fields``: the kind's own."""
        if "reasons" in fields:
            fields["reasons"] = tuple(fields["reasons"])
        ev = Event(t_s, EventKind(kind), detail, **fields)
        self.events.append(ev)
        for tap in self.taps:
            tap(ev)

    def column(self, name: str) -> np.ndarray:
        i = COLUMNS.index(name)
        vals = [r[i] for r in self.rows]
        try:
            return np.asarray(vals, dtype=float)
        except (TypeError, ValueError):
            return np.asarray(vals, dtype=object)

    def csv_text(self) -> str:
        """``flight.csv``: six significant digits a value, ten for the time (s): a real-time
        flight's clock reads ~1e5 s, where six digits left 0.1 s and ten control steps a stamp;
        a lock-step flight's times (< 1000 s, 5 ms steps) read as they did."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(COLUMNS)
        it = COLUMNS.index("t_s")
        for r in self.rows:
            w.writerow(
                [(f"{v:.10g}" if i == it else f"{v:.6g}") if isinstance(v, float) else v for i, v in enumerate(r)]
            )
        return buf.getvalue()

    def save(self, folder: Path, summary: FlightSummary) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        write_atomic(folder / "flight.csv", self.csv_text())
        rec = {
            "meta": self.meta,
            "events": [e.to_json() for e in self.events],
            "risk_points": [{"t_s": t, "points": p, "source": s} for t, p, s in self.risk_points],
            "perception_ms": self.perception_ms,
            "network_ms": self.network_ms,
            "plans": [{"t_s": t, "predicted_m": p, "reference_m": r} for t, p, r in self.plans],
        }
        write_atomic(folder / "record.json", json.dumps(json_safe(rec)))
        write_atomic(folder / "summary.json", summary.to_json())


#: A vehicle whose centre is this close to the take-off ground (m) is on it.
GROUND_CONTACT_M = 0.01


def _row_durations(t: np.ndarray) -> np.ndarray:
    """Each row's time until the next, s (0 for the last)."""
    return np.diff(t, append=t[-1]) if len(t) else t


def _ground_time(t: np.ndarray, down_m: np.ndarray, mask: np.ndarray) -> float:
    """Seconds of the rows in ``mask`` spent on the ground (each row until the next)."""
    if len(t) < 2:
        return 0.0
    dt = _row_durations(t)
    on = mask & (down_m >= -GROUND_CONTACT_M)
    return float(dt[on].sum())


def summarize(rec: FlightRecorder, extra: dict[str, Any]) -> FlightSummary:
    """The flight's summary: its figures from its rows, and ``extra``, what only the caller
    knows (the outcome: ``reached_goal``, ``world``...; the truth: ``collided``...)."""
    t = rec.column("t_s")
    # Rows where rnav commands the vehicle (not the take-off, not the autopilot's landing).
    in_control = ("flying", "holding", "braking")
    flying = np.array(
        [
            r[COLUMNS.index("mission_state")] in in_control and r[COLUMNS.index("action")] not in ("stop", "land")
            for r in rec.rows
        ],
        dtype=bool,
    )
    p = (
        np.stack([rec.column("north_m"), rec.column("east_m"), rec.column("down_m")], axis=1)
        if rec.rows
        else np.zeros((0, 3))
    )
    v = (
        np.stack([rec.column("vn_m_s"), rec.column("ve_m_s"), rec.column("vd_m_s")], axis=1)
        if rec.rows
        else np.zeros((0, 3))
    )
    speed = np.linalg.norm(v, axis=1) if len(v) else np.zeros(0)
    fly_t = t[flying] if len(t) else t
    min_cbf = rec.column("min_cbf")[flying] if rec.rows else np.zeros(0)
    finite_cbf = min_cbf[np.isfinite(min_cbf)] if len(min_cbf) else min_cbf
    status = [r[COLUMNS.index("nmpc_status")] for r in rec.rows]
    # The path as the integral of the speed: summing position differences at the control rate
    # counts an estimate's noise as distance (rnav fly on a noisy estimate read 76 m for 30 m).
    path = float((speed[flying] * _row_durations(t)[flying]).sum()) if flying.sum() > 1 else 0.0
    flight_time = float(fly_t[-1] - fly_t[0]) if len(fly_t) > 1 else 0.0
    figures: dict[str, Any] = {
        "min_cbf": float(finite_cbf.min()) if len(finite_cbf) else math.inf,
        "flight_time_s": flight_time,
        "max_speed_m_s": float(speed[flying].max()) if flying.any() else 0.0,
        "mean_speed_m_s": path / flight_time if flight_time > 0 else 0.0,
        "path_length_m": path,
        "nmpc_ms": stats(list(rec.column("nmpc_ms")) if rec.rows else []),
        "perception_ms": stats(rec.perception_ms),
        "network_ms": stats(rec.network_ms),
        "cbf_negative_fraction": float((finite_cbf < 0).mean()) if len(finite_cbf) else 0.0,
        # Height above the take-off ground while rnav commands (the pose columns are the
        # simulator's truth in simulation); a row at the ground is a ground contact.
        "min_height_m": float(-p[flying, 2].max()) if flying.any() else math.nan,
        "ground_contact_s": _ground_time(t, p[:, 2], flying),
        "nmpc_failed_steps": int(sum(1 for s in status if s not in ("OK", "SOFTENED", "", "none"))),
        "nmpc_softened_steps": int(sum(1 for s in status if s == "SOFTENED")),
        "control_steps": len(rec.rows),
        "moving_point_steps": rec.moving_steps,
        "events": len(rec.events),
    }
    return FlightSummary(**{**figures, **extra})
