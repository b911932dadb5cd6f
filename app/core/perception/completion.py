"""Depth completion: the sensed depth, extended by a polynomial fit of the relative depth.

min_{c} sum_{(i,j) in M} [ y(i,j) - sum_k c_k x(i,j)^k ]^2 over valid pixels M only, with
x the network's relative depth and y the sensed depth (``space="depth"``, as the paper
writes it) or its inverse (``space="disparity"``, as the authors' code does; Depth Anything
outputs affine-invariant inverse depth). The completed depth is the fit evaluated
everywhere (inverted back in disparity space), clamped to a configured range; where the
sensor measured, its value is kept.

Fits with too few valid pixels or ill-conditioned normal equations keep the previous
coefficients (and say so in the diagnostics); without any previous fit, the frame has
only its sensed depth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from app.core.types import FloatArray


@dataclass(frozen=True)
class CompletionConfig:
    """See :class:`app.settings.CompletionSettings` for the meaning and units."""

    order: int = 2
    space: Literal["depth", "disparity"] = "disparity"
    ema_alpha: float | None = None
    robust: Literal["none", "irls", "ransac"] = "none"
    depth_min_m: float = 0.1
    depth_max_m: float = 20.0
    min_valid_px: int = 300
    max_fit_px: int = 4000
    max_condition: float = 1e10
    keep_sensed: bool = True


@dataclass
class CompletionResult:
    """``depth_m`` (H, W) float32 completed depth; ``status`` one of ok / previous / none."""

    depth_m: np.ndarray
    status: str
    coeffs: FloatArray | None
    valid_px: int
    diagnostics: dict[str, float | str] = field(default_factory=dict)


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
    A = V.T @ V
    cond = float(np.linalg.cond(A))
    if not math.isfinite(cond):
        return np.full(order + 1, np.nan), math.inf
    cs = np.linalg.solve(A, V.T @ y)
    # Back to raw powers: sum_k cs_k ((x - mu)/sd)^k.
    raw = np.zeros(order + 1)
    for k, ck in enumerate(cs):
        # ((x - mu)/sd)^k = sum_j C(k, j) x^j (-mu)^(k-j) / sd^k
        for j in range(k + 1):
            raw[j] += ck * math.comb(k, j) * (-mu) ** (k - j) / sd**k
    return raw, cond


def _polyval(c: FloatArray, x: np.ndarray) -> np.ndarray:
    out = np.full_like(x, c[-1])
    for ck in c[-2::-1]:
        out *= x
        out += ck
    return out


class DepthCompletion:
    """Stateful completion (the EMA and the fallback coefficients live here).

    Parameters
    ----------
    cfg : fit order, space, smoothing and limits.
    seed : for the RANSAC option's sampling.
    """

    def __init__(self, cfg: CompletionConfig, seed: int = 0) -> None:
        self.cfg = cfg
        self._coeffs: FloatArray | None = None
        self._rng = np.random.default_rng(seed)

    def reset(self) -> None:
        self._coeffs = None

    @property
    def coeffs(self) -> FloatArray | None:
        return self._coeffs

    def _target(self, depth: FloatArray) -> FloatArray:
        return 1.0 / depth if self.cfg.space == "disparity" else depth

    def fit(self, x: FloatArray, y_depth: FloatArray) -> tuple[FloatArray | None, float, str]:
        """Fit on samples (relative depth ``x``, sensed depth ``y_depth``); returns (coeffs, cond, note)."""
        cfg = self.cfg
        y = self._target(y_depth)
        if cfg.robust == "ransac":
            return self._ransac(x, y)
        c, cond = _fit_poly(x, y, cfg.order)
        if cfg.robust == "irls" and math.isfinite(cond):
            for _ in range(3):
                r = y - _polyval(c, x)
                s = 1.4826 * float(np.median(np.abs(r))) + 1e-9
                k = 1.345 * s
                w = np.where(np.abs(r) <= k, 1.0, k / np.maximum(np.abs(r), 1e-12))
                c, cond = _fit_poly(x, y, cfg.order, w)
        return c, cond, "irls" if cfg.robust == "irls" else "ls"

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

    def complete(self, depth_sensed_m: np.ndarray, rel: np.ndarray) -> CompletionResult:
        """Complete one frame.

        Parameters
        ----------
        depth_sensed_m : (H, W) float32, metres, 0 = invalid.
        rel : (H, W) float32 relative depth from the network (same resolution).
        """
        cfg = self.cfg
        valid = (depth_sensed_m > 0) & np.isfinite(rel) & np.isfinite(depth_sensed_m)
        n_valid = int(np.count_nonzero(valid))
        diag: dict[str, float | str] = {"valid_px": float(n_valid)}
        status = "ok"
        coeffs: FloatArray | None = None
        if n_valid >= cfg.min_valid_px:
            idx = np.flatnonzero(valid.ravel())
            if len(idx) > cfg.max_fit_px:
                idx = idx[:: len(idx) // cfg.max_fit_px + 1]
            x = rel.ravel()[idx].astype(np.float64)
            y = depth_sensed_m.ravel()[idx].astype(np.float64)
            c, cond, how = self.fit(x, y)
            diag["condition"] = cond
            diag["fit"] = how
            if c is None or not np.all(np.isfinite(c)) or cond > cfg.max_condition:
                status = "previous"
                diag["fallback"] = "ill-conditioned fit"
            else:
                if cfg.ema_alpha is not None and self._coeffs is not None:
                    c = cfg.ema_alpha * c + (1 - cfg.ema_alpha) * self._coeffs
                coeffs = c
                resid = self._target(y) - _polyval(c, x)
                diag["fit_rmse"] = float(np.sqrt(np.mean(resid * resid)))
        else:
            status = "previous"
            diag["fallback"] = f"{n_valid} valid pixels < {cfg.min_valid_px}"
        if coeffs is None:
            coeffs = self._coeffs
            if coeffs is None:
                status = "none"
        else:
            self._coeffs = coeffs
        if coeffs is None:
            out = np.where(valid, depth_sensed_m, np.float32(np.inf)).astype(np.float32)
            return CompletionResult(out, status, None, n_valid, diag)
        pred = _polyval(coeffs.astype(np.float32), rel.astype(np.float32, copy=False))
        if cfg.space == "disparity":
            # Non-positive disparity means "beyond any range": the far clamp.
            with np.errstate(divide="ignore", invalid="ignore"):
                pred = np.where(pred > 1.0 / cfg.depth_max_m, 1.0 / pred, cfg.depth_max_m)
        np.clip(pred, cfg.depth_min_m, cfg.depth_max_m, out=pred)
        pred = np.nan_to_num(pred, nan=cfg.depth_max_m).astype(np.float32, copy=False)
        if cfg.keep_sensed:
            np.copyto(pred, depth_sensed_m, where=valid)
        return CompletionResult(pred, status, coeffs, n_valid, diag)
