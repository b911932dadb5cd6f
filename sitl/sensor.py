"""What a D435i and a monocular depth network would make of a rendered view.

- :class:`D435iModel`: sensed depth from the true optical-axis depth: invalid (0) beyond the
  range limit or closer than the minimum, noise growing with the square of the distance
  (stereo), invalid pixels on both sides of depth discontinuities (edges), and a random
  fraction of invalid pixels.
- :class:`SimulatedDepthNet`: what a network such as Depth Anything gives: relative
  *inverse* depth known only up to an unknown affine map that drifts over time, with a mild
  non-affinity and noise. It sees the whole scene (no range limit), which is what depth
  completion exploits. Clearly a simulation: it derives its output from the renderer's truth.
"""

from __future__ import annotations

import math

import numpy as np

from sitl.settings import SensorArtifacts, SimDepthNet


class NoiseBank:
    """Pre-drawn standard-normal and uniform fields, reused with random offsets and flips.

    Drawing 76 800 normals costs about 1 ms per frame here; picking a shifted, flipped
    field from a bank of 8 costs a copy, with no visible repetition for a flight.
    """

    def __init__(self, shape: tuple[int, int], rng: np.random.Generator, n: int = 8) -> None:
        self.rng = rng
        H, W = shape
        self.normal = rng.standard_normal((n, H + 16, W + 16), dtype=np.float32)
        self.uniform = rng.random((n, H + 16, W + 16), dtype=np.float32)
        self.shape = shape

    def _pick(self, bank: np.ndarray) -> np.ndarray:
        H, W = self.shape
        k, dy, dx, flip = self.rng.integers(0, [len(bank), 16, 16, 4])
        f = bank[k, dy : dy + H, dx : dx + W]
        if flip & 1:
            f = f[::-1]
        if flip & 2:
            f = f[:, ::-1]
        return f

    def normal_field(self) -> np.ndarray:
        return self._pick(self.normal)

    def uniform_field(self) -> np.ndarray:
        return self._pick(self.uniform)


class D435iModel:
    """Sensed depth (float32, metres, 0 = invalid) from the true depth (inf = nothing hit)."""

    def __init__(self, cfg: SensorArtifacts, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng
        self._bank: NoiseBank | None = None

    def _noise(self, shape: tuple[int, int]) -> NoiseBank:
        if self._bank is None or self._bank.shape != shape:
            self._bank = NoiseBank(shape, self.rng)
        return self._bank

    def sense(self, depth_true_m: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        z = depth_true_m.astype(np.float32, copy=True)
        if not cfg.enabled:
            z[~np.isfinite(z)] = 0.0
            return z
        finite = np.isfinite(z)
        z_f = np.where(finite, z, 0.0).astype(np.float32)
        valid = finite & (z_f >= cfg.depth_min_m) & (z_f <= cfg.depth_max_m)
        bank = self._noise(z.shape)  # type: ignore[arg-type]
        if cfg.noise_coeff_1_m > 0:
            z_f += np.float32(cfg.noise_coeff_1_m) * z_f * z_f * bank.normal_field()
        if cfg.edge_width_px > 0 and cfg.edge_threshold_m > 0:
            zz = np.where(finite, z, np.float32(1e3))
            edge = np.zeros(z.shape, dtype=bool)
            dx = np.abs(np.diff(zz, axis=1)) > cfg.edge_threshold_m
            dy = np.abs(np.diff(zz, axis=0)) > cfg.edge_threshold_m
            edge[:, 1:] |= dx
            edge[:, :-1] |= dx
            edge[1:, :] |= dy
            edge[:-1, :] |= dy
            for _ in range(cfg.edge_width_px - 1):
                grown = edge.copy()
                grown[:, 1:] |= edge[:, :-1]
                grown[:, :-1] |= edge[:, 1:]
                grown[1:, :] |= edge[:-1, :]
                grown[:-1, :] |= edge[1:, :]
                edge = grown
            valid &= ~edge
        if cfg.invalid_fraction > 0:
            valid &= bank.uniform_field() >= cfg.invalid_fraction
        return np.where(valid, z_f, 0.0).astype(np.float32)


class SimulatedDepthNet:
    """Relative inverse depth with an unknown, slowly drifting affine map (see module docstring).

    ``relative_depth(depth_true_m, t_s)`` returns HxW float32, larger = nearer, like Depth
    Anything's output.
    """

    def __init__(self, cfg: SimDepthNet, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng
        self.scale = math.exp(rng.uniform(math.log(cfg.scale_range[0]), math.log(cfg.scale_range[1])))
        self.shift = rng.uniform(*cfg.shift_range)
        self._last_t: float | None = None
        self._bank: NoiseBank | None = None

    def relative_depth(self, depth_true_m: np.ndarray, t_s: float) -> np.ndarray:
        cfg = self.cfg
        if self._last_t is not None and t_s > self._last_t and cfg.drift_per_s > 0:
            s = cfg.drift_per_s * math.sqrt(t_s - self._last_t)
            lo, hi = math.log(cfg.scale_range[0]), math.log(cfg.scale_range[1])
            self.scale = math.exp(min(max(math.log(self.scale) + s * self.rng.standard_normal(), lo), hi))
            self.shift = min(
                max(self.shift + 0.1 * s * self.rng.standard_normal(), cfg.shift_range[0]), cfg.shift_range[1]
            )
        self._last_t = t_s
        z = np.where(np.isfinite(depth_true_m), depth_true_m, np.float32(cfg.far_m))
        np.maximum(z, np.float32(0.05), out=z)
        inv = np.float32(self.scale) / z
        if cfg.gamma != 1.0:
            np.power(inv, np.float32(cfg.gamma), out=inv)
        if cfg.noise_std > 0:
            if self._bank is None or self._bank.shape != z.shape:
                self._bank = NoiseBank(z.shape, self.rng)  # type: ignore[arg-type]
            inv *= 1.0 + np.float32(cfg.noise_std) * self._bank.normal_field()
        inv += np.float32(self.shift)
        return inv
