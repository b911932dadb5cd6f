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

import numba as nb
import numpy as np

from sitl.settings import SensorArtifacts, SimDepthNet

_NONE = np.zeros((0, 0), dtype=np.float32)  # an artefact switched off
#: a strided (4, 4) view, the array kind of the bank's fields: what the kernels' warm-ups pass
_FIELD = np.zeros((4, 8), dtype=np.float32)[:, ::2]


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _sense_kernel(z, normal, uniform, zmin, zmax, c1, thr, width, invalid, out):  # pragma: no cover - compiled
    """:meth:`D435iModel.sense` in one pass, bit for bit the numpy formulation it replaces.

    ``z`` (H, W) float32 true depth (inf = nothing); ``normal``/``uniform`` (H, W) float32
    noise fields (empty: that artefact is off); thresholds float32, as numpy compares a
    float32 array with a Python float; ``width`` the edge band in px (0: no edges); ``out``
    (H, W) float32 sensed depth, 0 = invalid.
    """
    H, W = z.shape
    valid = np.empty((H, W), np.bool_)
    for v in range(H):
        for u in range(W):
            zt = z[v, u]
            fin = np.isfinite(zt)
            zf = zt if fin else np.float32(0.0)
            valid[v, u] = fin and zf >= zmin and zf <= zmax
            if normal.shape[0] > 0:
                zf = zf + c1 * zf * zf * normal[v, u]
            out[v, u] = zf
    if width > 0:
        edge = np.zeros((H, W), np.bool_)
        big = np.float32(1e3)
        for v in range(H):
            for u in range(W):
                a = z[v, u] if np.isfinite(z[v, u]) else big
                if u + 1 < W:
                    b = z[v, u + 1] if np.isfinite(z[v, u + 1]) else big
                    if abs(b - a) > thr:
                        edge[v, u] = True
                        edge[v, u + 1] = True
                if v + 1 < H:
                    b = z[v + 1, u] if np.isfinite(z[v + 1, u]) else big
                    if abs(b - a) > thr:
                        edge[v, u] = True
                        edge[v + 1, u] = True
        for _ in range(width - 1):
            grown = edge.copy()
            for v in range(H):
                for u in range(W):
                    if edge[v, u]:
                        if u > 0:
                            grown[v, u - 1] = True
                        if u + 1 < W:
                            grown[v, u + 1] = True
                        if v > 0:
                            grown[v - 1, u] = True
                        if v + 1 < H:
                            grown[v + 1, u] = True
            edge = grown
        for v in range(H):
            for u in range(W):
                if edge[v, u]:
                    valid[v, u] = False
    for v in range(H):
        for u in range(W):
            if uniform.shape[0] > 0 and not uniform[v, u] >= invalid:
                valid[v, u] = False
            if not valid[v, u]:
                out[v, u] = np.float32(0.0)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _relative_kernel(d, far, scale, gamma, noise_std, normal, shift, out):  # pragma: no cover - compiled
    """:meth:`SimulatedDepthNet.relative_depth`'s map in one pass (float32 throughout, bit for
    bit the numpy formulation): ``(scale / max(z, 0.05)) ** gamma * (1 + noise_std n) + shift``,
    the sky at ``far``; ``gamma`` 1 skips the power, an empty ``normal`` the noise."""
    H, W = d.shape
    lo = np.float32(0.05)
    one = np.float32(1.0)
    for v in range(H):
        for u in range(W):
            z = d[v, u] if np.isfinite(d[v, u]) else far
            if z < lo:
                z = lo
            inv = scale / z
            if gamma != one:
                inv = inv**gamma
            if normal.shape[0] > 0:
                inv = inv * (one + noise_std * normal[v, u])
            out[v, u] = inv + shift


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

    def warmup(self) -> None:
        """Compile (or load) the kernel now, for the array kinds a flight passes (the noise
        fields are strided views of the bank), drawing nothing from the generator."""
        cfg = self.cfg
        if not cfg.enabled:
            return
        f32 = np.float32
        normal = _FIELD if cfg.noise_coeff_1_m > 0 else _NONE
        uniform = _FIELD if cfg.invalid_fraction > 0 else _NONE
        z = np.ones((4, 4), dtype=np.float32)
        edges = cfg.edge_width_px if cfg.edge_threshold_m > 0 else 0
        _sense_kernel(z, normal, uniform, f32(0.2), f32(3.0), f32(0.01), f32(0.3), edges, f32(0.0), np.empty_like(z))

    def sense(self, depth_true_m: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        if not cfg.enabled:
            z = depth_true_m.astype(np.float32, copy=True)
            z[~np.isfinite(z)] = 0.0
            return z
        z = np.ascontiguousarray(depth_true_m, dtype=np.float32)
        bank = self._noise(z.shape)  # type: ignore[arg-type]
        # The fields are drawn in the order the artefacts apply (the generator's sequence).
        normal = bank.normal_field() if cfg.noise_coeff_1_m > 0 else _NONE
        edges = cfg.edge_width_px if cfg.edge_threshold_m > 0 else 0
        uniform = bank.uniform_field() if cfg.invalid_fraction > 0 else _NONE
        out = np.empty(z.shape, dtype=np.float32)
        f32 = np.float32
        _sense_kernel(
            z,
            normal,
            uniform,
            f32(cfg.depth_min_m),
            f32(cfg.depth_max_m),
            f32(cfg.noise_coeff_1_m),
            f32(cfg.edge_threshold_m),
            edges,
            f32(cfg.invalid_fraction),
            out,
        )
        return out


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

    def warmup(self) -> None:
        """Compile (or load) the kernel now, for the array kinds a flight passes, drawing nothing."""
        f32 = np.float32
        normal = _FIELD if self.cfg.noise_std > 0 else _NONE
        z = np.ones((4, 4), dtype=np.float32)
        _relative_kernel(z, f32(80.0), f32(1.0), f32(self.cfg.gamma), f32(0.01), normal, f32(0.0), np.empty_like(z))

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
        normal = _NONE
        if cfg.noise_std > 0:
            if self._bank is None or self._bank.shape != depth_true_m.shape:
                self._bank = NoiseBank(depth_true_m.shape, self.rng)  # type: ignore[arg-type]
            normal = self._bank.normal_field()
        out = np.empty(depth_true_m.shape, dtype=np.float32)
        f32 = np.float32
        _relative_kernel(
            np.ascontiguousarray(depth_true_m, dtype=np.float32),
            f32(cfg.far_m),
            f32(self.scale),
            f32(cfg.gamma),
            f32(cfg.noise_std),
            normal,
            f32(self.shift),
            out,
        )
        return out
