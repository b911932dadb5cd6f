"""``rnav bench perception``: speed of the per-frame geometry, of the depth networks, and the
accuracy of depth completion (a table like the paper's Table I).

1. **Pipeline speed**, per resolution (160x120, 320x240, 640x480), on one pinned core:
   completion + TTC + pooling + size filter + top-K + back-projection, i.e.
   :meth:`Perception.process` on simulated forest frames, side by side in the same run with a
   straightforward reference implementation of the same steps (textbook least squares on all
   valid pixels, TTC and pooling cell by cell in Python loops, a Python filter and sort), and
   the ratio. Each call is timed separately with ``perf_counter``.
2. **Network inference**, per backend and resolution: Depth Anything V2 ViT-S through
   transformers (torch) and the same network exported to ONNX (onnxruntime). The weights are
   random (none are downloaded here); inference time does not depend on their values.
3. **Completion accuracy** on simulated frames from several worlds, with the *simulated*
   depth network (affine-invariant inverse depth from the renderer's truth, drifting, with a
   mild non-linearity and noise): RMSE and AbsRel of the completed depth against the
   renderer's ground truth, for orders 1/2/3 in depth and disparity space, over all pixels
   with a true depth in 0.1-20 m and over those beyond the sensor's 3 m only.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import time
from typing import Any

import numpy as np

from app.core.geometry import cam_to_world, euler_to_quat, quat_to_rot
from app.core.perception.completion import DepthCompletion
from app.core.types import CameraIntrinsics, RgbdFrame, VehicleState
from app.flight.perceive import build_perception
from app.settings import Settings
from app.verify.bench.common import machine, pin_one_core, stats_ms, table, write_json

RESOLUTIONS = ((160, 120), (320, 240), (640, 480))


def _frames(settings: Settings, world: str, n: int, seed: int) -> list[tuple[RgbdFrame, VehicleState, np.ndarray]]:
    from sitl.sim import Simulation
    from sitl.world import load_world

    sim = Simulation(settings.sim_spec(), load_world(world), seed)
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        x = np.zeros(13)
        x[0:3] = [rng.uniform(0, 24), rng.uniform(-2, 2), -rng.uniform(1.0, 2.2)]
        x[3:6] = [rng.uniform(1.5, 5.0), rng.uniform(-1, 1), rng.uniform(-0.3, 0.3)]
        x[6:10] = euler_to_quat(rng.uniform(-0.15, 0.15), rng.uniform(-0.3, 0.1), rng.uniform(-0.3, 0.3))
        sim.plant.x[:] = x
        f = sim.capture(k / 60.0, k + 1)
        rel = sim.depth_net.relative_depth(f.truth_depth_m, f.t_s)
        out.append((f, VehicleState.from_vector(f.t_s, x), rel))
    return out


def reference_process(
    settings: Settings, intr: CameraIntrinsics, frame: RgbdFrame, state: VehicleState, rel: np.ndarray
) -> list[tuple[float, int, int, float]]:
    """The same steps written the straightforward way (the baseline of the ratio)."""
    c = settings.perception.completion
    p = settings.perception
    depth = frame.depth_m
    valid = depth > 0
    x, y = rel[valid].astype(np.float64), depth[valid].astype(np.float64)
    yt = 1.0 / y if c.space == "disparity" else y
    V = np.vander(x, c.order + 1)
    coef = np.linalg.lstsq(V, yt, rcond=None)[0]
    pred = np.polyval(coef, rel.astype(np.float64))
    if c.space == "disparity":
        pred = np.where(pred > 1.0 / c.depth_max_m, 1.0 / np.maximum(pred, 1e-9), c.depth_max_m)
    comp = np.clip(pred, c.depth_min_m, c.depth_max_m)
    comp = np.where(valid, depth, comp)
    extr = settings.camera.camera_extrinsics()
    R = quat_to_rot(state.q_wxyz)
    v = extr.R_body_cam.T @ (R.T @ state.v_world_m_s)
    P = p.pool_size_px
    H, W = comp.shape
    cands = []
    for r0 in range(0, H, P):
        for c0 in range(0, W, P):
            best = (math.inf, -1, -1)
            for vv in range(r0, min(r0 + P, H)):
                for uu in range(c0, min(c0 + P, W)):
                    dx, dy = (uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy
                    n = math.sqrt(dx * dx + dy * dy + 1.0)
                    closing = (dx * v[0] + dy * v[1] + v[2]) / n
                    if closing > 1e-3:
                        t = comp[vv, uu] / closing
                        if t < best[0]:
                            best = (t, uu, vv)
            if best[1] >= 0:
                cands.append(best)
    n = float(np.linalg.norm(v))
    uc, vc = (
        (intr.fx * v[0] / v[2] + intr.cx, intr.fy * v[1] / v[2] + intr.cy) if v[2] > 0.3 * n else (intr.cx, intr.cy)
    )
    kept = []
    for t, uu, vv in cands:
        d = float(comp[vv, uu])
        hx = (settings.vehicle.size_m[0] / 2 + p.footprint_margin_m) * intr.fx / d
        hy = (settings.vehicle.size_m[1] / 2 + p.footprint_margin_m) * intr.fy / d
        if t <= p.max_ttc_s and abs(uu - uc) <= hx and abs(vv - vc) <= hy:
            kept.append((t, uu, vv, d))
    kept.sort()
    out = []
    for t, uu, vv, d in kept[: p.max_points]:
        s = np.array([[(uu - intr.cx) * d / intr.fx, (vv - intr.cy) * d / intr.fy, d]])
        cam_to_world(s, extr, R, state.p_world_m)
        out.append((t, uu, vv, d))
    return out


def _scaled_settings(base: Settings, w: int, h: int) -> Settings:
    i = base.camera.camera_intrinsics().scaled(w, h)
    return base.with_overrides(
        {"camera": {"width": w, "height": h, "intrinsics": {"fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy}}}
    )


def bench_pipeline(base: Settings, frames_per_res: int, ref_frames: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for w, h in RESOLUTIONS:
        s = _scaled_settings(base, w, h)
        frames = _frames(s, "forest", frames_per_res, seed=11)
        intr = frames[0][0].intrinsics
        perc = build_perception(s, intr, s.camera.camera_extrinsics())
        perc.process(*frames[0][:2], frames[0][2])  # warm-up
        t_fast = []
        for f, st, rel in frames:
            t0 = time.perf_counter()
            perc.process(f, st, rel)
            t_fast.append(time.perf_counter() - t0)
        t_ref = []
        for f, st, rel in frames[:ref_frames]:
            t0 = time.perf_counter()
            reference_process(s, intr, f, st, rel)
            t_ref.append(time.perf_counter() - t0)
        fast, ref = stats_ms(t_fast), stats_ms(t_ref)
        out[f"{w}x{h}"] = {
            "median_ms": fast["median_ms"],
            "p95_ms": fast["p95_ms"],
            "max_ms": fast["max_ms"],
            "reference_median_ms": ref["median_ms"],
            "reference_p95_ms": ref["p95_ms"],
            "ratio_reference_over_rnav": ref["median_ms"] / fast["median_ms"],
            "frames": fast["n"],
            "reference_frames": ref["n"],
        }
    return out


def _tiny_or_vits(encoder: str = "vits") -> Any:
    import torch
    from transformers import DepthAnythingForDepthEstimation

    from app.core.perception.depth_net import depth_anything_config

    torch.manual_seed(0)
    return DepthAnythingForDepthEstimation(depth_anything_config(encoder)).eval()  # type: ignore[arg-type]


def _time_calls(fn: Any, arg: Any, n: int) -> dict[str, float]:
    """``fn(arg)`` once to warm up, then ``n`` timed calls: :func:`stats_ms` of them."""
    fn(arg)
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn(arg)
        ts.append(time.perf_counter() - t0)
    return stats_ms(ts)


def bench_network(iters: dict[str, int], tmpdir: str) -> dict[str, Any]:
    import torch

    from app.core.perception.depth_net import DepthAnythingNet, OnnxDepthNet, export_onnx

    out: dict[str, Any] = {}
    model = _tiny_or_vits("vits")
    n_params = sum(p.numel() for p in model.parameters())
    device = "cuda" if torch.cuda.is_available() else "cpu"
    for w, h in RESOLUTIONS:
        rgb = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
        size = (w + (14 - w % 14) % 14, h + (14 - h % 14) % 14)
        tnet = DepthAnythingNet(None, device=device, input_size=size, model=model)  # type: ignore[arg-type]
        st = _time_calls(tnet.relative_depth, rgb, iters[f"{w}x{h}"])
        out[f"depth_anything_v2@{w}x{h}"] = {
            "median_ms": st["median_ms"],
            "p95_ms": st["p95_ms"],
            "device": device,
            "threads": torch.get_num_threads(),
            "params": n_params,
            "input": f"{size[0]}x{size[1]}",
        }
        path = export_onnx(model.to("cpu"), os.path.join(tmpdir, f"da_vits_{w}x{h}.onnx"), input_size=size)
        onet = OnnxDepthNet(path)
        st = _time_calls(onet.relative_depth, rgb, iters[f"{w}x{h}"])
        out[f"onnx@{w}x{h}"] = {
            "median_ms": st["median_ms"],
            "p95_ms": st["p95_ms"],
            "device": onet.device,
            "threads": 1,
            "input": f"{size[0]}x{size[1]}",
        }
        model = model.to(device)
    return out


def bench_accuracy(base: Settings, worlds: tuple[str, ...], frames: int) -> dict[str, Any]:
    data = {w: _frames(base, w, frames, seed=5) for w in worlds}
    out: dict[str, Any] = {}
    for order in (1, 2, 3):
        for space in ("depth", "disparity"):
            se, ar, se_far, ar_far = [], [], [], []
            for w in worlds:
                comp = DepthCompletion(
                    dataclasses.replace(
                        base.perception_config().completion,
                        order=order,
                        space=space,
                        ema_alpha=None,
                        keep_sensed=False,
                        beyond_range="clamp",
                    )
                )
                for f, _, rel in data[w]:
                    r = comp.complete(f.depth_m, rel)
                    gt = f.truth_depth_m
                    assert gt is not None
                    m = np.isfinite(gt) & (gt > 0.1) & (gt < 20)
                    e = r.depth_m[m] - gt[m]
                    se.append(e**2)
                    ar.append(np.abs(e) / gt[m])
                    far = m & (f.depth_m == 0) & (gt > 3)
                    e2 = r.depth_m[far] - gt[far]
                    se_far.append(e2**2)
                    ar_far.append(np.abs(e2) / gt[far])
            out[f"order{order}_{space}"] = {
                "rmse_m": float(np.sqrt(np.concatenate(se).mean())),
                "absrel": float(np.concatenate(ar).mean()),
                "rmse_beyond_3m_m": float(np.sqrt(np.concatenate(se_far).mean())),
                "absrel_beyond_3m": float(np.concatenate(ar_far).mean()),
            }
    return out


def run(json_path: str | None, quick: bool = False, network: bool = True) -> dict[str, Any]:
    import tempfile

    base = Settings().with_overrides({"perception": {"depth_net": {"backend": "simulated"}}})
    res: dict[str, Any] = {"machine": machine()}
    core = pin_one_core()
    res["pinned_core"] = core
    n = 40 if quick else 200
    res["resolutions"] = bench_pipeline(base, n, ref_frames=3 if quick else 10)
    rows = [
        [k, v["median_ms"], v["p95_ms"], v["reference_median_ms"], v["ratio_reference_over_rnav"]]
        for k, v in res["resolutions"].items()
    ]
    print("Per-frame perception (completion + TTC + pooling + filter + top-K + back-projection), one core")
    print(table(rows, ["resolution", "median ms", "p95 ms", "reference median ms", "ratio ref/rnav"]))
    if network:
        with contextlib.suppress(AttributeError, OSError):
            os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
        it = {"160x120": 3, "320x240": 2, "640x480": 1} if quick else {"160x120": 10, "320x240": 8, "640x480": 4}
        with tempfile.TemporaryDirectory() as tmp:
            res["network"] = bench_network(it, tmp)
        rows = [[k, v["median_ms"], v["p95_ms"], v["device"], v["threads"]] for k, v in res["network"].items()]
        print("\nDepth network inference, Depth Anything V2 ViT-S (random weights; time does not depend on them)")
        print(table(rows, ["backend@resolution", "median ms", "p95 ms", "device", "threads"]))
        print("  paper (Jetson Orin NX, TensorRT): 7.3 / 19 / 185.1 ms at 160x120 / 320x240 / 640x480")
    worlds = ("forest", "poles", "indoor", "soccer_goal")
    res["accuracy"] = bench_accuracy(base, worlds, 4 if quick else 15)
    res["accuracy_note"] = (
        "SIMULATED depth network (affine-invariant inverse depth from the renderer's truth, "
        "drifting scale and shift, gamma 0.9, 1% noise); D435i model with a 3 m range"
    )
    rows = [
        [k, v["rmse_m"], v["absrel"], v["rmse_beyond_3m_m"], v["absrel_beyond_3m"]] for k, v in res["accuracy"].items()
    ]
    print(f"\nDepth completion accuracy on simulated frames ({', '.join(worlds)}), simulated network")
    print(table(rows, ["fit", "RMSE m", "AbsRel", "RMSE >3 m", "AbsRel >3 m"]))
    write_json(json_path, res)
    return res
