"""``rnav bench render``: time to render and sense one RGB-D frame, along the default flight path.

Each frame is timed separately (``time.perf_counter`` around the call) on one pinned core,
after a warm-up frame (numba compiles on first use, then loads from its cache).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from app.core.geometry import R_BODY_CAM_FORWARD
from app.settings import Settings
from app.verify.bench.common import machine, pin_one_core, stats_ms, table, write_json
from sitl.render import Renderer
from sitl.sensor import D435iModel, SimulatedDepthNet
from sitl.world import load_world


def run(
    json_path: str | None, frames: int = 300, worlds: tuple[str, ...] = ("forest", "poles", "indoor")
) -> dict[str, Any]:
    core = pin_one_core()
    s = Settings()
    intr = s.camera.camera_intrinsics()
    out: dict[str, Any] = {
        "machine": machine(),
        "pinned_core": core,
        "resolution": f"{intr.width}x{intr.height}",
        "frames": frames,
        "worlds": {},
    }
    rows = []
    for name in worlds:
        world = load_world(name)
        r = Renderer(world, intr)
        sensor = D435iModel(s.sim.artifacts, np.random.default_rng(0))
        net = SimulatedDepthNet(s.sim.depth_net, np.random.default_rng(1))
        r.render(np.array([0.0, 0.0, -1.5]), R_BODY_CAM_FORWARD)  # warm-up
        t_render, t_sense, t_net = [], [], []
        for k in range(frames):
            p = np.array([30.0 * k / frames, 0.3 * np.sin(k / 20), -1.5])
            t0 = time.perf_counter()
            view = r.render(p, R_BODY_CAM_FORWARD)
            t1 = time.perf_counter()
            sensor.sense(view.depth_m)
            t2 = time.perf_counter()
            net.relative_depth(view.depth_m, k / 60)
            t3 = time.perf_counter()
            t_render.append(t1 - t0)
            t_sense.append(t2 - t1)
            t_net.append(t3 - t2)
        res = {
            "render": stats_ms(t_render),
            "d435i_model": stats_ms(t_sense),
            "simulated_net": stats_ms(t_net),
            "obstacles": world.n_obstacles,
        }
        out["worlds"][name] = res
        rows.append(
            [
                name,
                world.n_obstacles,
                res["render"]["median_ms"],
                res["render"]["p95_ms"],
                res["d435i_model"]["median_ms"],
                res["simulated_net"]["median_ms"],
            ]
        )
    print(f"RGB-D rendering at {out['resolution']}, {frames} frames per world along the default path, one core")
    print(table(rows, ["world", "obstacles", "render med ms", "render p95 ms", "D435i model ms", "sim. network ms"]))
    write_json(json_path, out)
    return out
