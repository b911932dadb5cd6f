"""Flight report figure: top-down path with obstacles and risk points, minimum CBF value,
speed, height above the take-off ground, NMPC solve time and the risk points constrained over time. Also ``rnav report
RECORD`` (re-renders a saved record)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle, Polygon

from app.records.summary import FlightSummary


def load_record(folder: Path) -> tuple[dict[str, np.ndarray], dict[str, Any], FlightSummary | None]:
    """(columns of flight.csv, record.json, summary.json) of a saved flight."""
    folder = Path(folder)
    with open(folder / "flight.csv", newline="") as f:
        rows = list(csv.reader(f))
    header, data = rows[0], rows[1:]
    cols: dict[str, np.ndarray] = {}
    for i, name in enumerate(header):
        vals = [r[i] for r in data]
        try:
            cols[name] = np.array([float(v) if v not in ("", "nan") else math.nan for v in vals])
        except ValueError:
            cols[name] = np.array(vals, dtype=object)
    record = json.loads((folder / "record.json").read_text())
    summary = FlightSummary.load(folder / "summary.json") if (folder / "summary.json").exists() else None
    return cols, record, summary


def _num(x: Any, spec: str = ".2f") -> str:
    """A summary number for a title; n/a when it is missing (a real flight has no ground truth)."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return "n/a"
    return format(v, spec) if math.isfinite(v) else "n/a"


def _draw_world(ax: Any, world: dict[str, Any]) -> None:
    for c in world.get("cylinders", []):
        ax.add_patch(Circle((c[1], c[0]), c[2], color="saddlebrown", alpha=0.8, lw=0))
    for b in world.get("boxes", []):
        n, e, _d, hn, he, _hd, cy, sy = b
        corners = []
        for sn, se in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
            ln, le = sn * hn, se * he
            corners.append((e + sy * ln + cy * le, n + cy * ln - sy * le))
        ax.add_patch(Polygon(corners, color="slategray", alpha=0.7, lw=0))
    for s in world.get("spheres", []):
        ax.add_patch(Circle((s[1], s[0]), s[3], color="steelblue", alpha=0.7, lw=0))


def _map_panel(ax: Any, fig: Any, cols: dict[str, np.ndarray], meta: dict[str, Any], record: dict[str, Any]) -> None:
    """The top view: the world, the risk points, the reference and the path coloured by speed."""
    _draw_world(ax, meta.get("world_geometry", {}))
    pts = [p for r in record.get("risk_points", []) for p in r["points"]]
    if pts:
        P = np.array(pts)
        ax.scatter(P[:, 1], P[:, 0], s=3, c="red", alpha=0.25, label="risk points", lw=0)
    ax.plot(cols["ref_east_m"], cols["ref_north_m"], "--", color="gray", lw=1, label="reference")
    sc = ax.scatter(cols["east_m"], cols["north_m"], c=_speed(cols), s=2, cmap="viridis", label="path (colour: speed)")
    fig.colorbar(sc, ax=ax, label="speed [m/s]", shrink=0.6)
    goal = meta.get("goal_ned_m")
    if goal:
        ax.plot(goal[1], goal[0], "*", color="gold", ms=16, mec="k", label="goal")
    ax.plot(0, 0, "s", color="k", ms=6, label="take-off")
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    n = cols["north_m"][np.isfinite(cols["north_m"])]
    e = cols["east_m"][np.isfinite(cols["east_m"])]
    if len(n):
        ax.set_ylim(min(n.min(), 0) - 2, max(n.max(), goal[0] if goal else 0) + 2)
        half = max(6.0, float(np.abs(e).max()) + 3)
        ax.set_xlim(-half, half)
    ax.legend(loc="lower right", fontsize=8)


def _speed(cols: dict[str, np.ndarray]) -> np.ndarray:
    return np.hypot(np.hypot(cols["vn_m_s"], cols["ve_m_s"]), cols["vd_m_s"])


def _cbf_panel(ax: Any, tt: np.ndarray, cols: dict[str, np.ndarray]) -> None:
    """The smallest CBF value over time, with the true clearance where the record has it."""
    cbf = cols["min_cbf"]
    ax.plot(tt, cbf, lw=1, color="tab:blue", label="min h_k (risk points)")
    if "clearance_m" in cols and np.isfinite(cols["clearance_m"]).any():
        ax2 = ax.twinx()
        ax2.plot(tt, cols["clearance_m"], lw=1, color="tab:green", alpha=0.7)
        ax2.set_ylabel("true clearance [m]", color="tab:green")
    ax.axhline(0.0, color="red", lw=0.8)
    ax.set_ylabel("min CBF h [m^2]")
    finite = cbf[np.isfinite(cbf)]
    if len(finite):
        ax.set_ylim(min(-0.5, finite.min() - 0.5), min(30.0, finite.max() + 1))
    ax.legend(loc="upper right", fontsize=8)


def _speed_panel(ax: Any, tt: np.ndarray, cols: dict[str, np.ndarray]) -> None:
    ax.plot(tt, _speed(cols), lw=1, color="tab:purple", label="speed [m/s]")
    if "dist_drag_1_s" in cols and np.isfinite(cols["dist_drag_1_s"]).any():
        # The disturbance estimate at the vehicle's velocity: |f - c v|, m/s^2.
        f = np.stack([cols[f"dist_{a}_m_s2"] for a in ("north", "east", "down")], axis=1)
        v = np.stack([cols[k] for k in ("vn_m_s", "ve_m_s", "vd_m_s")], axis=1)
        d = np.linalg.norm(f - cols["dist_drag_1_s"][:, None] * v, axis=1)
        ax.plot(tt, d, lw=0.8, color="tab:cyan", label="disturbance estimate |f - c v| [m/s^2]")
        ax.legend(loc="upper left", fontsize=7)
    if "nu" in cols:
        ax_nu = ax.twinx()
        ax_nu.plot(tt, cols["nu"], lw=0.8, color="tab:orange", alpha=0.8)
        ax_nu.set_ylabel("nu", color="tab:orange")
        ax_nu.set_ylim(0, 1.05)
    ax.set_ylabel("speed [m/s]")


def _height_panel(ax: Any, tt: np.ndarray, cols: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    """Height above the take-off ground (the truth in simulation, and the estimate) and the floor."""
    ax.plot(tt, -cols["down_m"], lw=1, color="tab:brown", label="height (truth in simulation)")
    if "est_down_m" in cols and np.isfinite(cols["est_down_m"]).any():
        ax.plot(tt, -cols["est_down_m"], lw=0.8, color="tab:olive", alpha=0.7, label="height, estimate")
    floor = (meta.get("settings") or {}).get("nmpc", {}).get("min_altitude_m")
    if floor is not None:
        ax.axhline(float(floor), color="tab:orange", lw=0.8, ls="--", label="ground barrier floor")
    ax.axhline(0.0, color="red", lw=0.8)
    ax.set_ylabel("height above take-off ground [m]")
    ax.set_ylim(bottom=-0.1)
    ax.legend(loc="upper right", fontsize=7)
    if "hover_thrust" in cols and np.isfinite(cols["hover_thrust"]).any():
        ax2 = ax.twinx()  # the thrust mapping's hover thrust (the online estimate)
        ax2.plot(tt, cols["hover_thrust"], lw=0.8, color="tab:gray", alpha=0.8)
        ax2.set_ylabel("hover thrust", color="tab:gray")


def _timing_panel(ax: Any, tt: np.ndarray, cols: dict[str, np.ndarray]) -> None:
    ax.plot(tt, cols["nmpc_ms"], lw=0.6, color="tab:gray")
    ax.set_ylabel("NMPC step [ms]")
    ax.set_xlabel("time [s]")
    ms = cols["nmpc_ms"][np.isfinite(cols["nmpc_ms"])]
    if len(ms):
        ax.set_ylim(0, float(np.percentile(ms, 99.5)) * 1.3 + 0.1)
    if "n_points" in cols and np.isfinite(cols["n_points"]).any():
        ax2 = ax.twinx()  # the risk points the step constrained (the memory's chosen K)
        ax2.plot(tt, cols["n_points"], lw=0.8, color="tab:red", alpha=0.7)
        ax2.set_ylabel("risk points constrained", color="tab:red")
        ax2.set_ylim(bottom=0)


def render_report(
    cols: dict[str, np.ndarray], record: dict[str, Any], summary: FlightSummary | None, out_png: Path
) -> Path:
    """Write the five-panel report figure: the top view, CBF, speed, height, NMPC step time."""
    t = cols["t_s"]
    tt = t - (t[0] if len(t) else 0.0)
    fig = plt.figure(figsize=(13, 10), constrained_layout=True)
    gs = fig.add_gridspec(4, 2, width_ratios=[1.15, 1])
    ax_map = fig.add_subplot(gs[:, 0])
    ax_cbf = fig.add_subplot(gs[0, 1])
    meta = record.get("meta", {})
    _map_panel(ax_map, fig, cols, meta, record)
    clearance = summary.min_clearance_m if summary is not None else None
    min_cbf = summary.min_cbf if summary is not None else None
    verdict = summary.verdict() if summary is not None else "no summary"
    ax_map.set_title(
        f"{meta.get('world', '?')} / {meta.get('mission', '?')} @ {meta.get('cruise_speed_m_s', '?')} m/s: "
        f"{verdict}\nmin clearance {_num(clearance)} m, min h {_num(min_cbf)} m^2"
    )
    _cbf_panel(ax_cbf, tt, cols)
    _speed_panel(fig.add_subplot(gs[1, 1], sharex=ax_cbf), tt, cols)
    _height_panel(fig.add_subplot(gs[2, 1], sharex=ax_cbf), tt, cols, meta)
    _timing_panel(fig.add_subplot(gs[3, 1], sharex=ax_cbf), tt, cols)
    fig.suptitle("rnav flight report", fontsize=12)
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def report_folder(folder: Path) -> Path:
    cols, record, summary = load_record(folder)
    return render_report(cols, record, summary, Path(folder) / "report.png")
