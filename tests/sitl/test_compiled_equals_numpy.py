"""The compiled kernels of the lock-step speed-up (#18) give the numpy formulation's bits.

Each reference below is the numpy code the kernel replaced, kept here verbatim in substance:
a lock-step flight must stay the same flight (``rnav bench golden``), so the kernels are
held to equality, not to a tolerance.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math

import numpy as np
import pytest

from app.core.control.quad_model import QuadParams
from app.core.control.trajectory import MinJerkTrajectory, ReferenceTable
from app.core.geometry import R_BODY_CAM_FORWARD
from app.settings import Settings
from sitl.estimate import EstimateModel
from sitl.render import Renderer
from sitl.sensor import D435iModel, NoiseBank, SimulatedDepthNet
from sitl.settings import EstimateSettings, SensorArtifacts, SimDepthNet
from sitl.world import load_world, shipped_worlds


def _sense_numpy(model: D435iModel, depth_true_m: np.ndarray) -> np.ndarray:
    """``D435iModel.sense`` as it was in numpy (commit 35e2a74), on ``model``'s generator."""
    cfg = model.cfg
    z = depth_true_m.astype(np.float32, copy=True)
    finite = np.isfinite(z)
    z_f = np.where(finite, z, 0.0).astype(np.float32)
    valid = finite & (z_f >= cfg.depth_min_m) & (z_f <= cfg.depth_max_m)
    bank = model._noise(z.shape)  # type: ignore[arg-type]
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


_LIBM = ctypes.CDLL(ctypes.util.find_library("m"))
_LIBM.powf.restype = ctypes.c_float
_LIBM.powf.argtypes = (ctypes.c_float, ctypes.c_float)


def _powf(a: np.ndarray, g: float) -> np.ndarray:
    """``a ** g`` element by element with the C library's ``powf``, float32.

    What numpy's float32 ``np.power`` computed on the machines the kernel was written on; on a
    CPU with AVX-512 (X86_V4) numpy dispatches it to its own SIMD routine instead, whose last
    bit differs from ``powf`` on ~20 % of the elements, so the reference would depend on the
    machine. The kernel calls ``powf`` (numba lowers float32 ``**`` to it) on every machine."""
    g32 = float(np.float32(g))
    return np.array([_LIBM.powf(x, g32) for x in a.ravel().tolist()], dtype=np.float32).reshape(a.shape)


def _relative_numpy(net: SimulatedDepthNet, depth_true_m: np.ndarray, t_s: float) -> np.ndarray:
    """``SimulatedDepthNet.relative_depth`` as it was in numpy (commit 35e2a74), on ``net``'s generator."""
    cfg = net.cfg
    if net._last_t is not None and t_s > net._last_t and cfg.drift_per_s > 0:
        s = cfg.drift_per_s * math.sqrt(t_s - net._last_t)
        lo, hi = math.log(cfg.scale_range[0]), math.log(cfg.scale_range[1])
        net.scale = math.exp(min(max(math.log(net.scale) + s * net.rng.standard_normal(), lo), hi))
        net.shift = min(max(net.shift + 0.1 * s * net.rng.standard_normal(), cfg.shift_range[0]), cfg.shift_range[1])
    net._last_t = t_s
    z = np.where(np.isfinite(depth_true_m), depth_true_m, np.float32(cfg.far_m))
    np.maximum(z, np.float32(0.05), out=z)
    inv = np.float32(net.scale) / z
    if cfg.gamma != 1.0:
        inv = _powf(inv, cfg.gamma)
    if cfg.noise_std > 0:
        if net._bank is None or net._bank.shape != z.shape:
            net._bank = NoiseBank(z.shape, net.rng)  # type: ignore[arg-type]
        inv *= 1.0 + np.float32(cfg.noise_std) * net._bank.normal_field()
    inv += np.float32(net.shift)
    return inv


def _frames(n: int) -> list[np.ndarray]:
    """Rendered depth along a path through the forest and indoors, and frames of random depth
    with values on the thresholds (0.2, 3.0 m: the comparisons' float32 rounding matters)."""
    intr = Settings().camera.camera_intrinsics()
    out = []
    for name in ("forest", "indoor"):
        r = Renderer(load_world(name), intr)
        for k in range(n):
            p = np.array([0.7 * k, 0.4 * math.sin(k), -1.5])
            out.append(r.render(p, R_BODY_CAM_FORWARD).depth_m)
    rng = np.random.default_rng(7)
    for _ in range(n):
        d = rng.uniform(0.05, 9.0, (intr.height, intr.width)).astype(np.float32)
        d[rng.random(d.shape) < 0.1] = np.float32(0.2)
        d[rng.random(d.shape) < 0.1] = np.float32(3.0)
        d[:, : rng.integers(0, 80)] = np.inf
        out.append(d)
    return out


@pytest.mark.parametrize(
    "cfg",
    [
        SensorArtifacts(),
        SensorArtifacts(edge_width_px=3),
        SensorArtifacts(edge_width_px=0, invalid_fraction=0.0),
        SensorArtifacts(noise_coeff_1_m=0.0, edge_threshold_m=0.0),
    ],
)
def test_the_d435i_kernel_is_the_numpy_model_bit_for_bit(cfg: SensorArtifacts) -> None:
    model, reference = D435iModel(cfg, np.random.default_rng(3)), D435iModel(cfg, np.random.default_rng(3))
    valid = 0
    for depth in _frames(4):
        got = model.sense(depth)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, _sense_numpy(reference, depth))
        valid += np.count_nonzero(got)
    assert valid > 10_000  # not a comparison of empty frames


@pytest.mark.parametrize("cfg", [SimDepthNet(), SimDepthNet(gamma=1.0), SimDepthNet(noise_std=0.0)])
def test_the_simulated_network_kernel_is_the_numpy_model_bit_for_bit(cfg: SimDepthNet) -> None:
    net, reference = SimulatedDepthNet(cfg, np.random.default_rng(4)), SimulatedDepthNet(cfg, np.random.default_rng(4))
    for k, depth in enumerate(_frames(3)):
        got = net.relative_depth(depth, 0.05 * k)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, _relative_numpy(reference, depth, 0.05 * k))


def _estimate_numpy(m: EstimateModel, t_s: float, x_true: np.ndarray) -> np.ndarray:
    """``EstimateModel.estimate`` as it was, one draw per error (commit 35e2a74)."""
    from app.core.geometry import quat_mul

    c = m.cfg
    x = m._delayed(t_s, np.asarray(x_true, float))
    dt = 0.0 if m._t_last is None else max(t_s - m._t_last, 0.0)
    m._t_last = t_s
    if c.bias_walk_m_sqrt_s > 0 and dt > 0:
        m.bias_m[0:2] += c.bias_walk_m_sqrt_s * math.sqrt(dt) * m.rng.standard_normal(2)
        n = float(np.linalg.norm(m.bias_m[0:2]))
        if n > c.bias_max_m:
            m.bias_m[0:2] *= c.bias_max_m / n
    out = x.copy()
    out[0:3] += m.bias_m + c.pos_noise_m * m.rng.standard_normal(3)
    out[3:6] += c.vel_noise_m_s * m.rng.standard_normal(3)
    if c.att_noise_rad > 0:
        half = 0.5 * c.att_noise_rad * m.rng.standard_normal(3)
        dq = np.array([1.0, *half])
        out[6:10] = quat_mul(out[6:10], dq / np.linalg.norm(dq))
    out[10:13] += c.rate_noise_rad_s * m.rng.standard_normal(3)
    return out


@pytest.mark.parametrize(
    "cfg",
    [
        EstimateSettings(delay_s=0.02, pos_noise_m=0.05, vel_noise_m_s=0.05, att_noise_rad=0.01, rate_noise_rad_s=0.02),
        EstimateSettings(pos_noise_m=0.05, bias_walk_m_sqrt_s=0.3, bias_max_m=0.2, height_bias_m=0.1),
        EstimateSettings(vel_noise_m_s=0.1, att_noise_rad=0.02, bias_walk_m_sqrt_s=0.05),
    ],
)
def test_the_estimate_draws_one_sample_as_one_draw_per_error_did(cfg: EstimateSettings) -> None:
    a, b = EstimateModel(cfg, np.random.default_rng(5)), EstimateModel(cfg, np.random.default_rng(5))
    x = np.array([1.0, 2.0, -1.5, 0.5, 0.1, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.0])
    for k in range(300):
        got = a.estimate(0.01 * k, x)
        np.testing.assert_array_equal(got, _estimate_numpy(b, 0.01 * k, x))
    assert np.any(got != x)  # noisy: the draws were compared, not the truth


def _lookup_numpy(tab: ReferenceTable, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    f = np.clip(np.asarray(t_s, dtype=float) / tab.dt_s, 0.0, len(tab.t_s) - 1.0)
    i0 = np.minimum(f.astype(int), len(tab.t_s) - 2)
    w = (f - i0)[:, None]
    x = (1 - w) * tab.x[i0] + w * tab.x[i0 + 1]
    x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
    u = (1 - w) * tab.u[i0] + w * tab.u[i0 + 1]
    return x, u


def test_the_reference_table_kernel_is_the_numpy_lookup_bit_for_bit() -> None:
    traj = MinJerkTrajectory(np.array([[0, 0, -1.5], [12, 4, -2.5], [25, -3, -1.5], [40, 0, -1.5]]), 7.0, 4.0)
    tab = ReferenceTable(traj, QuadParams(), dt_s=0.01)
    rng = np.random.default_rng(9)
    t = np.concatenate([[-1.0, 0.0, traj.duration_s, traj.duration_s + 3.0], rng.uniform(0, traj.duration_s, 500)])
    x, u = tab.lookup(t)
    xr, ur = _lookup_numpy(tab, t)
    np.testing.assert_array_equal(x, xr)
    np.testing.assert_array_equal(u, ur)


def test_one_point_distance_is_the_many_points_formula_bit_for_bit() -> None:
    rng = np.random.default_rng(11)
    for name in shipped_worlds():
        world = load_world(name)
        for t in (0.0, 2.7):
            w = world.at(t)
            P = np.column_stack([rng.uniform(-5, 45, 800), rng.uniform(-12, 12, 800), rng.uniform(-7, 0.5, 800)])
            np.testing.assert_array_equal([w.distance(p) for p in P], w.distances(P), err_msg=name)
