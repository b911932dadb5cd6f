"""Depth completion: the sensed depth, extended by a polynomial fit of the relative depth.

min_{c} sum_{(i,j) in M} [ y(i,j) - sum_k c_k x(i,j)^k ]^2 over valid pixels M only, with
x the network's relative depth and y the sensed depth (``space="depth"``, as the paper
writes it) or its inverse (``space="disparity"``, as the authors' code does; Depth Anything
outputs affine-invariant inverse depth). The completed depth is the fit evaluated
everywhere (inverted back in disparity space), clamped to a configured range; where the
sensor measured, its value is kept.

The fit is trusted only so far past what it was fitted on: its error grows with the distance
of the extrapolation in units of the samples' spread (the 5th-95th percentile band of the
fit's target, disparity or depth). On development seed 0 of the shipped forest, poles and
empty worlds (the simulated network against the renderer's truth), the completed depth's 5th
percentile ratio to the truth was >= 0.86 within 2 widths past the band and 0.36-0.70 beyond
3, and the completed risk points past 3 widths were 79-88 % phantoms against <= 2 % within
2: with the ground alone in view (2.3-3.3 m of it sensed from 1.5 m up) the band is narrow
and the far field and the sky came out metres too near. With ``max_extrapolation`` the
completion's range ends there (or at ``depth_max_m``, the nearer); ``beyond_range`` says
what lies past it. rnav's default is 3 widths: at 2, a bar swinging across the path (the
shipped ``swinging`` world) was seen too late and hit.

Fits with too few valid pixels or ill-conditioned normal equations keep the previous
coefficients (and say so in the diagnostics); without any previous fit, the frame has
only its sensed depth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from app.core.perception.kernels import apply_completion, fit_rmse, gather_valid, normal_equations
from app.core.types import FloatArray


@dataclass(frozen=True)
class CompletionConfig:
    """The depth completion's configuration; no defaults: rnav derives every field from its
    settings (:class:`app.settings.CompletionSettings`, which gives the meaning and units)."""

    order: int
    space: Literal["depth", "disparity"]
    ema_alpha: float | None
    robust: Literal["none", "irls", "ransac"]
    depth_min_m: float
    depth_max_m: float
    min_valid_px: int
    max_fit_px: int
    max_condition: float
    keep_sensed: bool
    beyond_range: Literal["none", "clamp"]
    max_extrapolation: float | None
    rel_median_px: int


@dataclass
class CompletionResult:
    """``depth_m`` (H, W) float32 completed depth; ``status`` one of ok / previous / none."""

    depth_m: np.ndarray
    status: str
    coeffs: FloatArray | None
    valid_px: int
    diagnostics: dict[str, float | str] = field(default_factory=dict)


def _to_raw(cs: FloatArray, mu: float, sd: float) -> FloatArray:
    """Coefficients of ``sum_k cs_k ((x - mu) / sd)^k`` in raw powers of x."""
    raw = np.zeros(len(cs))
    for k, ck in enumerate(cs):
        # ((x - mu)/sd)^k = sum_j C(k, j) x^j (-mu)^(k-j) / sd^k
        for j in range(k + 1):
            raw[j] += ck * math.comb(k, j) * (-mu) ** (k - j) / sd**k
    return raw


def _solve_normal(A: FloatArray, b: FloatArray) -> tuple[FloatArray, float]:
    """Solve the (symmetric) normal equations; returns (solution, 2-norm condition number of A)."""
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
        return np.full(len(b), np.nan), math.inf
    ev = np.linalg.eigvalsh(A)
    cond = math.inf if ev[0] <= 0.0 else float(ev[-1] / ev[0])
    if not math.isfinite(cond):
        return np.full(len(b), np.nan), math.inf
    return np.asarray(np.linalg.solve(A, b), dtype=np.float64), cond


def _fit_poly(x: FloatArray, y: FloatArray, order: int, w: FloatArray | None = None) -> tuple[FloatArray, float]:
    """Weighted least squares ``y ~ sum c_k x^k``; returns (c in powers of x, condition number).

    The fit runs on standardised x for conditioning, then maps back to raw powers.
    """
    mu = float(x.mean())
    sd = float(x.std()) or 1.0
    xs = (x - mu) / sd
    V = np.vander(xs, order + 1, increasing=True)
    if w is not None:
        sw = np.sqrt(w)
        V = V * sw[:, None]
        y = y * sw
    cs, cond = _solve_normal(V.T @ V, V.T @ y)
    return _to_raw(cs, mu, sd), cond


def _polyval(c: FloatArray, x: np.ndarray) -> np.ndarray:
    out = np.full_like(x, c[-1])
    for ck in c[-2::-1]:
        out *= x
        out += ck
    return out


def denoise_relative(rel: np.ndarray, k: int) -> np.ndarray:
    """``rel`` (H, W) float32 median-filtered over k x k px (k 3 or 5; 0 or 1: as it is).

    Non-finite pixels (unknown) stay unknown and count as the farthest of the frame in their
    neighbours' windows (its smallest relative inverse depth), so they never make one nearer.
    """
    if k <= 1:
        return rel
    finite = np.isfinite(rel)
    if finite.all():
        return np.asarray(cv2.medianBlur(rel, k))
    if not finite.any():
        return rel
    out = np.asarray(cv2.medianBlur(np.where(finite, rel, rel[finite].min()), k))
    out[~finite] = np.nan
    return out


class DepthCompletion:
    """Stateful completion (the EMA and the fallback coefficients live here).

    Parameters
    ----------
    cfg : fit order, space, smoothing and limits.
    seed : for the RANSAC option's sampling.
    """

    def __init__(self, cfg: CompletionConfig, seed: int = 0) -> None:
        if cfg.order not in (1, 2, 3):
            raise ValueError(f"completion order must be 1, 2 or 3, got {cfg.order}")
        self.cfg = cfg
        self._coeffs: FloatArray | None = None
        #: the fit's support: 5th and 95th percentiles of its target (1/m or m), EMA'd with the
        #: coefficients and kept with them
        self._support: tuple[float, float] | None = None
        self._rng = np.random.default_rng(seed)
        self._x = np.empty(cfg.max_fit_px, dtype=np.float32)
        self._y = np.empty(cfg.max_fit_px, dtype=np.float32)

    def reset(self) -> None:
        self._coeffs = None
        self._support = None

    @property
    def coeffs(self) -> FloatArray | None:
        return self._coeffs

    def trusted_depth_m(self) -> float:
        """How far the completion reaches now, m: ``depth_max_m``, or nearer where the fit's
        extrapolation would go past ``max_extrapolation`` widths of its support."""
        cfg = self.cfg
        if cfg.max_extrapolation is None or self._support is None:
            return cfg.depth_max_m
        lo, hi = self._support
        w = hi - lo
        if cfg.space == "disparity":
            t_far = lo - cfg.max_extrapolation * w
            return cfg.depth_max_m if t_far * cfg.depth_max_m <= 1.0 else max(1.0 / t_far, cfg.depth_min_m)
        return min(hi + cfg.max_extrapolation * w, cfg.depth_max_m)

    def _new_support(self, y_depth: np.ndarray) -> tuple[float, float]:
        t = np.asarray(self._target(y_depth), dtype=np.float64)
        lo, hi = np.percentile(t, (5.0, 95.0))
        return float(lo), float(hi)

    def _target(self, depth: FloatArray) -> FloatArray:
        return 1.0 / depth if self.cfg.space == "disparity" else depth

    def fit(self, x: np.ndarray, y_depth: np.ndarray) -> tuple[FloatArray | None, float, str]:
        """Fit on samples (relative depth ``x``, sensed depth ``y_depth``); returns (coeffs, cond, note)."""
        cfg = self.cfg
        y = self._target(y_depth)
        if cfg.robust == "ransac":
            return self._ransac(x, y)
        if cfg.robust == "none":
            return self._fit_plain(x, y_depth)
        c, cond = _fit_poly(x, y, cfg.order)
        if cfg.robust == "irls" and math.isfinite(cond):
            for _ in range(3):
                r = y - _polyval(c, x)
                s = 1.4826 * float(np.median(np.abs(r))) + 1e-9
                k = 1.345 * s
                w = np.where(np.abs(r) <= k, 1.0, k / np.maximum(np.abs(r), 1e-12))
                c, cond = _fit_poly(x, y, cfg.order, w)
        return c, cond, "irls" if cfg.robust == "irls" else "ls"

    def _fit_plain(self, x: np.ndarray, y_depth: np.ndarray) -> tuple[FloatArray | None, float, str]:
        """The plain least-squares fit, its normal equations accumulated in one compiled pass."""
        m = self.cfg.order + 1
        A = np.empty((m, m))
        b = np.empty(m)
        mu, sd = normal_equations(x, y_depth, self.cfg.space == "disparity", self.cfg.order, A, b)
        cs, cond = _solve_normal(A, b)
        return _to_raw(cs, mu, sd), cond, "ls"

    def _ransac(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray | None, float, str]:
        cfg = self.cfg
        n = cfg.order + 1
        best_inl: np.ndarray | None = None
        scale = float(np.median(np.abs(y - np.median(y)))) + 1e-9
        thr = 0.05 * scale
        for _ in range(40):
            idx = self._rng.choice(len(x), size=n, replace=False)
            try:
                c = np.polyfit(x[idx], y[idx], cfg.order)[::-1]
            except (np.linalg.LinAlgError, ValueError):
                continue
            inl = np.abs(y - _polyval(c, x)) < thr
            if best_inl is None or inl.sum() > best_inl.sum():
                best_inl = inl
        if best_inl is None or best_inl.sum() < n:
            return None, math.inf, "ransac"
        c, cond = _fit_poly(x[best_inl], y[best_inl], cfg.order)
        return c, cond, "ransac"

    def _fit_frame(self, n_taken: int, diag: dict[str, float | str]) -> FloatArray | None:
        """This frame's coefficients from its ``n_taken`` samples, smoothed by the EMA (and the
        support with them), or None (ill-conditioned: the previous ones stand)."""
        cfg = self.cfg
        x = self._x[:n_taken]
        y = self._y[:n_taken]
        if cfg.robust != "none":
            x, y = x.astype(np.float64), y.astype(np.float64)
        c, cond, how = self.fit(x, y)
        diag["condition"] = cond
        diag["fit"] = how
        if c is None or not np.all(np.isfinite(c)) or cond > cfg.max_condition:
            diag["fallback"] = "ill-conditioned fit"
            return None
        sup = self._new_support(y) if cfg.max_extrapolation is not None else None
        if cfg.ema_alpha is not None and self._coeffs is not None:
            a = cfg.ema_alpha
            c = a * c + (1 - a) * self._coeffs
            if sup is not None and self._support is not None:
                sup = (a * sup[0] + (1 - a) * self._support[0], a * sup[1] + (1 - a) * self._support[1])
        self._support = sup
        diag["fit_rmse"] = float(fit_rmse(x, y, np.asarray(c, dtype=np.float64), cfg.space == "disparity"))
        return c

    def complete(self, depth_sensed_m: np.ndarray, rel: np.ndarray) -> CompletionResult:
        """Complete one frame.

        Parameters
        ----------
        depth_sensed_m : (H, W) float32, metres, 0 = invalid (already sanitised: no NaN or inf).
        rel : (H, W) float32 relative depth from the network (same resolution; non-finite = unknown).
        """
        cfg = self.cfg
        rel32 = denoise_relative(np.ascontiguousarray(rel, dtype=np.float32), cfg.rel_median_px)
        n_valid, n_taken, n_rel = gather_valid(depth_sensed_m, rel32, cfg.max_fit_px, self._x, self._y)
        diag: dict[str, float | str] = {"valid_px": float(n_valid)}
        status = "ok"
        coeffs: FloatArray | None = None
        if n_rel < 0.5 * rel32.size:  # a broken network output: sensed depth only, no extrapolation
            diag["fallback"] = f"network output non-finite at {rel32.size - n_rel} pixels"
            out = np.where(depth_sensed_m > 0, depth_sensed_m, np.float32(np.inf)).astype(np.float32)
            return CompletionResult(out, "none", None, n_valid, diag)
        if n_valid >= cfg.min_valid_px:
            coeffs = self._fit_frame(n_taken, diag)
            if coeffs is None:
                status = "previous"
        else:
            status = "previous"
            diag["fallback"] = f"{n_valid} valid pixels < {cfg.min_valid_px}"
        if coeffs is None:
            coeffs = self._coeffs
            if coeffs is None:
                status = "none"
        else:
            self._coeffs = coeffs
        out = np.empty(depth_sensed_m.shape, dtype=np.float32)
        if coeffs is None:
            out[...] = np.where(depth_sensed_m > 0, depth_sensed_m, np.float32(np.inf))
            return CompletionResult(out, status, None, n_valid, diag)
        reach = self.trusted_depth_m()
        diag["trusted_depth_m"] = reach
        apply_completion(
            depth_sensed_m,
            rel32,
            np.asarray(coeffs, dtype=np.float64),
            cfg.space == "disparity",
            cfg.depth_min_m,
            reach,
            cfg.keep_sensed,
            cfg.beyond_range == "none",
            out,
        )
        return CompletionResult(out, status, coeffs, n_valid, diag)
