"""``rnav perception``: the pipeline's intermediate images for one frame, like the paper's Figure 2.

RGB, sensed depth (with the D435i's range limit and holes), relative depth from the
network, completed depth, the TTC map with the pooling grid, and the selected risk points,
from a simulated view (a world and a pose) or a saved frame (``.npz`` with ``rgb`` and
``depth_m``, optionally ``truth_depth_m`` and intrinsics ``fx, fy, cx, cy``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from app.core.geometry import euler_to_quat
from app.core.perception.pipeline import PerceptionDebug
from app.core.types import CameraIntrinsics, PerceptionResult, RgbdFrame, VehicleState
from app.flight.perceive import build_perception
from app.settings import Settings


def simulated_frame(
    settings: Settings, world_name: str, pose: tuple[float, ...], seed: int = 0, speed_m_s: float = 3.0
) -> tuple[RgbdFrame, VehicleState, np.ndarray, Any]:
    """Render a frame at ``pose`` = (north, east, down, yaw_deg[, pitch_deg]) flying forward at ``speed_m_s``."""
    from sitl.sim import Simulation
    from sitl.world import load_world

    world = load_world(world_name)
    sim = Simulation(settings.sim_spec(), world, seed)
    n, e, d, yaw = pose[:4]
    pitch = pose[4] if len(pose) > 4 else 0.0
    q = euler_to_quat(0.0, math.radians(pitch), math.radians(yaw))
    v = speed_m_s * np.array([math.cos(math.radians(yaw)), math.sin(math.radians(yaw)), 0.0])
    x = np.concatenate([[n, e, d], v, q, np.zeros(3)])
    sim.plant.x[:] = x
    frame = sim.capture(0.0, 1)
    state = VehicleState.from_vector(0.0, x)
    rel = sim.depth_net.relative_depth(frame.truth_depth_m, 0.0)
    return frame, state, rel, world


def load_frame(path: Path, settings: Settings) -> tuple[RgbdFrame, VehicleState, np.ndarray | None]:
    """A frame saved as .npz (rgb, depth_m, optional rel, truth_depth_m, fx, fy, cx, cy, velocity)."""
    z = np.load(path)
    depth = z["depth_m"].astype(np.float32)
    H, W = depth.shape
    i = settings.camera.intrinsics
    intr = CameraIntrinsics(
        W,
        H,
        float(z.get("fx", i.fx)),
        float(z.get("fy", i.fy)),
        float(z.get("cx", i.cx)),
        float(z.get("cy", i.cy)),
    )
    frame = RgbdFrame(
        0.0,
        1,
        z.get("rgb", None),
        depth,
        intr,
        truth_depth_m=z.get("truth_depth_m", None),
    )
    v = z["velocity"] if "velocity" in z else np.array([3.0, 0.0, 0.0])
    state = VehicleState(0.0, np.zeros(3), np.asarray(v, float), np.array([1.0, 0, 0, 0]), np.zeros(3))
    rel = z["rel"].astype(np.float32) if "rel" in z else None
    return frame, state, rel


def figure(frame: RgbdFrame, res: PerceptionResult, dbg: PerceptionDebug, out_png: Path, title: str = "") -> Path:
    """The six-panel figure."""
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5), constrained_layout=True)
    ax = axes.ravel()
    if frame.rgb is not None:
        ax[0].imshow(frame.rgb)
    ax[0].set_title("RGB")
    sensed = np.where(frame.depth_m > 0, frame.depth_m, np.nan)
    vmax = 12.0
    im = ax[1].imshow(sensed, cmap="turbo", vmin=0, vmax=vmax)
    ax[1].set_title("sensed depth [m] (white: invalid)")
    fig.colorbar(im, ax=ax[1], shrink=0.7)
    if dbg.rel_depth is not None:
        im = ax[2].imshow(dbg.rel_depth, cmap="magma")
        fig.colorbar(im, ax=ax[2], shrink=0.7)
    ax[2].set_title("relative depth (network)")
    comp = np.where(np.isfinite(dbg.completed_depth_m), dbg.completed_depth_m, np.nan)
    im = ax[3].imshow(comp, cmap="turbo", vmin=0, vmax=vmax)
    fig.colorbar(im, ax=ax[3], shrink=0.7)
    ax[3].set_title(f"completed depth [m] ({res.source})")
    ttc = np.where(np.isfinite(dbg.ttc_s), dbg.ttc_s, np.nan)
    im = ax[4].imshow(ttc, cmap="inferno_r", vmin=0, vmax=5)
    fig.colorbar(im, ax=ax[4], shrink=0.7)
    P = 17
    H, W = ttc.shape
    for x in range(0, W, P):
        ax[4].axvline(x - 0.5, color="w", lw=0.3, alpha=0.4)
    for y in range(0, H, P):
        ax[4].axhline(y - 0.5, color="w", lw=0.3, alpha=0.4)
    ax[4].set_title("TTC [s] with the pooling grid")
    if frame.rgb is not None:
        ax[5].imshow(frame.rgb)
    for k, p in enumerate(res.points):
        ax[5].plot(p.pixel_uv[0], p.pixel_uv[1], "o", ms=8, mfc="none", mec="red", mew=2)
        ax[5].annotate(
            f"{p.ttc_s:.1f}s",
            p.pixel_uv,
            color="yellow",
            fontsize=7,
            xytext=(4, -4),
            textcoords="offset points",
        )
        if k == 0:
            ax[5].set_title(f"top-{len(res.points)} risk points (min TTC {res.min_ttc_s:.2f} s)")
    if not res.points:
        ax[5].set_title("no risk points")
    for a in ax:
        a.set_xticks([])
        a.set_yticks([])
    if title:
        fig.suptitle(title)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


def run_debug(
    settings: Settings,
    out_dir: Path,
    world: str | None,
    pose: tuple[float, ...],
    frame_file: Path | None = None,
    seed: int = 0,
) -> list[Path]:
    """Write ``perception.png`` (and the arrays as ``frame.npz``) into ``out_dir``."""
    if frame_file is not None:
        frame, state, rel = load_frame(frame_file, settings)
        label = str(frame_file)
    else:
        assert world is not None
        frame, state, rel, _ = simulated_frame(settings, world, pose, seed)
        label = f"{world} at N{pose[0]:.1f} E{pose[1]:.1f} D{pose[2]:.1f} yaw {pose[3]:.0f} deg, 3 m/s forward"
    perc = build_perception(settings, frame.intrinsics, settings.camera.camera_extrinsics(), seed)
    res, dbg = perc.process(frame, state, rel, keep_maps=True)
    assert dbg is not None
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    png = figure(frame, res, dbg, out_dir / "perception.png", label)
    np.savez_compressed(
        out_dir / "frame.npz",
        rgb=frame.rgb if frame.rgb is not None else np.zeros(0),
        depth_m=frame.depth_m,
        rel=rel if rel is not None else np.zeros(0),
        completed_m=dbg.completed_depth_m,
        ttc_s=dbg.ttc_s,
        truth_depth_m=frame.truth_depth_m if frame.truth_depth_m is not None else np.zeros(0),
        fx=frame.intrinsics.fx,
        fy=frame.intrinsics.fy,
        cx=frame.intrinsics.cx,
        cy=frame.intrinsics.cy,
        velocity=state.v_world_m_s,
    )
    return [png, out_dir / "frame.npz"]
