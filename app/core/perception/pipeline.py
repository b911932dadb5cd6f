"""Perception per frame: depth completion, TTC, pooling, size filter, top-K, back-projection.

The network's inference is separate (:mod:`app.core.perception.depth_net`): the runtime runs
it under a deadline and hands the result here, or ``None`` when there is none (backend
off, failed, or too slow), in which case the sensed depth alone is used within the
sensor's range.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from app.core.geometry import quat_to_rot
from app.core.perception.completion import CompletionConfig, DepthCompletion
from app.core.perception.kernels import measured_depth, sanitize_depth
from app.core.perception.tracks import EvidenceConfig, FreeSpaceEvidence
from app.core.perception.ttc import RiskSelector, SelectorConfig
from app.core.types import CameraExtrinsics, CameraIntrinsics, PerceptionResult, RgbdFrame, VehicleState


@dataclass(frozen=True)
class PerceptionConfig:
    """The pipeline's configuration (no defaults: :meth:`app.settings.Settings.perception_config`);
    ``raw_depth_max_m``: sensed depth beyond this is ignored, m; ``motion_evidence``: the
    free-space test of each point against an earlier frame (moving obstacles)."""

    selector: SelectorConfig
    completion: CompletionConfig
    raw_depth_max_m: float
    motion_evidence: EvidenceConfig | None  # None: no point is tested (every one static)


@dataclass
class PerceptionDebug:
    """Intermediate images of one frame, for the debug figures."""

    completed_depth_m: np.ndarray
    ttc_s: np.ndarray
    rel_depth: np.ndarray | None


class Perception:
    """The per-frame pipeline; holds the completion's state and the precomputed rays."""

    def __init__(self, intr: CameraIntrinsics, extr: CameraExtrinsics, cfg: PerceptionConfig, seed: int = 0) -> None:
        self.intr, self.extr, self.cfg = intr, extr, cfg
        self.completion = DepthCompletion(cfg.completion, seed)
        self.selector = RiskSelector(intr, extr, cfg.selector)
        self.evidence = None if cfg.motion_evidence is None else FreeSpaceEvidence(intr, extr, cfg.motion_evidence)

    def warmup(self) -> None:
        """Run every compiled kernel once on a synthetic frame (a wall 2 m ahead, moving towards it).

        numba compiles (or loads from its cache) on first use; that must happen before a
        flight, not in the control path. The completion's state is reset afterwards.
        """
        H, W = self.intr.height, self.intr.width
        depth = np.full((H, W), 2.0, dtype=np.float32)
        depth[: H // 2] = 0.0  # half invalid: the fit has something to extrapolate
        rel = np.full((H, W), 0.5, dtype=np.float32) + np.linspace(0, 0.1, W, dtype=np.float32)
        state = VehicleState(0.0, np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3))
        self.process(RgbdFrame(0.0, 0, None, depth, self.intr), state, rel)
        self.completion.reset()
        if self.evidence is not None:
            self.evidence.clear()
            self.evidence.warmup()

    def sanitize(self, depth_m: np.ndarray) -> tuple[np.ndarray, int, int]:
        """Sensed depth with NaN, inf, negative and saturated (> 65 m) values invalid (0).

        Returns (depth (H, W) float32, pixels fixed, pixels valid).
        """
        d = np.ascontiguousarray(depth_m, dtype=np.float32)
        out = np.empty_like(d)
        n_bad, n_valid = sanitize_depth(d, out, 65.0)
        return out, int(n_bad), int(n_valid)

    def process(
        self, frame: RgbdFrame, state: VehicleState, rel: np.ndarray | None, keep_maps: bool = False
    ) -> tuple[PerceptionResult, PerceptionDebug | None]:
        """Risk points of ``frame`` seen from ``state`` (the vehicle's state at the frame's time)."""
        t0 = time.perf_counter()
        depth, n_bad, n_valid = self.sanitize(frame.depth_m)
        valid_fraction = n_valid / depth.size if depth.size else 0.0
        corrupt_fraction = n_bad / depth.size if depth.size else 1.0
        diag: dict[str, float | str] = {}
        if n_bad:
            diag["bad_depth_px"] = float(n_bad)
        # Measured, not extrapolated: the sensor had a depth within its trusted range there;
        # `raw`: that depth, inf elsewhere (what is used without a completion).
        measured = np.empty(depth.shape, dtype=bool)
        raw = np.empty_like(depth)
        n_measured = measured_depth(depth, np.float32(self.cfg.raw_depth_max_m), measured, raw)
        if rel is not None and rel.shape == depth.shape:
            comp = self.completion.complete(depth, rel)
            completed = comp.depth_m
            source = "completed" if comp.status != "none" else "raw"
            if comp.status == "none":
                completed = raw  # sensed depth only, within the sensor's trusted range
            diag.update(comp.diagnostics)
            diag["completion"] = comp.status
        else:
            completed = raw
            source = "raw"
            diag["completion"] = "off" if rel is None else "network output of another shape"
        if source == "raw" and not n_measured:
            source = "none"
        R_wb = quat_to_rot(state.q_wxyz)
        v_cam = self.extr.R_body_cam.T @ (R_wb.T @ state.v_world_m_s)
        selected, ttc = self.selector.select(completed, v_cam, R_wb, state.p_world_m, measured)
        if self.evidence is not None:
            pw = np.array([p.p_world_m for p in selected], dtype=float).reshape(-1, 3)
            moved = self.evidence.test(frame.t_s, pw, completed, R_wb, state.p_world_m)
            selected = [p.with_moved(m) for p, m in zip(selected, moved.tolist(), strict=True)]
        points = tuple(p for p in selected if not p.watch)
        min_ttc = min((p.ttc_s for p in points), default=math.inf)
        diag["perception_ms"] = (time.perf_counter() - t0) * 1e3
        res = PerceptionResult(
            frame.t_s,
            points,
            min_ttc,
            source,
            diag,
            valid_fraction,
            corrupt_fraction,
            state.p_world_m.copy(),
            tuple(p for p in selected if p.watch),
        )
        dbg = PerceptionDebug(completed, ttc.copy(), rel) if keep_maps else None
        return res, dbg
