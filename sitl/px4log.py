"""Judge a flight from PX4's own log (ULog), with SIH's ground truth, not from rnav's estimate.

PX4 SITL with the SIH quadrotor logs its simulated truth as
``vehicle_local_position_groundtruth`` (NED, origin where SIH started: the take-off point,
ground at down = 0), next to its estimate (``vehicle_local_position``) and its modes
(``vehicle_status``). :func:`judge_ulog` reduces one log to the figures issue #15 asks for:
true height, time on the ground, true centre-to-surface distance against the world file,
the height estimate's offset, the failsafe delay after the last setpoint, the end state.

Times are PX4's (seconds since its boot). Needs pyulog (the dev extra).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sitl.world import World

# vehicle_status (msg/versioned/VehicleStatus.msg)
NAV_OFFBOARD, NAV_RTL, NAV_LAND, NAV_LOITER, NAV_TAKEOFF = 14, 5, 18, 4, 17
ARMED = 2
NAV_NAMES = {0: "manual", 1: "altctl", 2: "posctl", 4: "hold", 5: "rtl", 14: "offboard", 17: "takeoff", 18: "land"}
#: Below this true height (m) the vehicle counts as on the ground (SIH's ground is down = 0).
ON_GROUND_M = 0.05


@dataclass(frozen=True)
class Px4Verdict:
    """One flight, judged from PX4's log (heights and distances in m, times in s).

    ``offboard_*``: while PX4 was in OFFBOARD (rnav in control). ``min_clearance_m``: the
    true centre-to-surface distance to the world's obstacles, whole armed flight.
    ``on_ground_offboard_s``: time in OFFBOARD with the true height below ON_GROUND_M.
    ``failsafe_after_last_setpoint_s``: from the last rates setpoint PX4 took in OFFBOARD
    to the first mode after it (NaN when it never left OFFBOARD).
    ``rate_lag_ms``: how late SIH's true roll and pitch rates follow the rate setpoints in
    OFFBOARD (the delay that fits best, mean of the two axes; NaN without OFFBOARD).
    """

    log: str
    offboard_s: float
    offboard_min_true_height_m: float
    on_ground_offboard_s: float
    min_clearance_m: float
    max_true_height_m: float
    height_estimate_offset_at_arming_m: float
    modes: list[str]
    mode_after_offboard: str
    failsafe_after_last_setpoint_s: float
    ended_disarmed: bool
    final_true_xy_m: tuple[float, float]
    land_detect_s: float
    rate_lag_ms: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _topic(ulog: Any, name: str) -> dict[str, np.ndarray] | None:
    for d in ulog.data_list:
        if d.name == name and d.multi_id == 0:
            return {k: np.asarray(v) for k, v in d.data.items()}
    return None


def _sih_log(path: str | Path) -> tuple[Any, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The ULog at ``path`` and its SIH truth and status topics (ValueError if it has none)."""
    from pyulog import ULog

    ulog = ULog(str(path))
    gt = _topic(ulog, "vehicle_local_position_groundtruth")
    st = _topic(ulog, "vehicle_status")
    if gt is None or st is None:
        raise ValueError(f"{path}: no vehicle_local_position_groundtruth / vehicle_status (not an SIH log?)")
    return ulog, gt, st


def _mode_changes(st: dict[str, np.ndarray]) -> list[tuple[float, str]]:
    """``vehicle_status``'s navigation state at each change: ``[(t s, name)]`` (:data:`NAV_NAMES`)."""
    changes: list[tuple[float, str]] = []
    for t, n in zip(st["timestamp"] * 1e-6, st["nav_state"].astype(int), strict=True):
        name = NAV_NAMES.get(int(n), str(int(n)))
        if not changes or changes[-1][1] != name:
            changes.append((float(t), name))
    return changes


def _intervals(t: np.ndarray, on: np.ndarray, t_end: float) -> list[tuple[float, float]]:
    """[start, end) intervals where the step signal ``on`` (sampled at ``t``) is true."""
    out: list[tuple[float, float]] = []
    start: float | None = None
    for ti, v in zip(t, on, strict=True):
        if v and start is None:
            start = float(ti)
        elif not v and start is not None:
            out.append((start, float(ti)))
            start = None
    if start is not None:
        out.append((start, t_end))
    return out


def judge_ulog(path: str | Path, world: World) -> Px4Verdict:
    """The :class:`Px4Verdict` of the ULog at ``path`` against ``world`` (the world rnav saw)."""
    ulog, gt, st = _sih_log(path)
    t_gt = gt["timestamp"] * 1e-6
    p = np.stack([gt["x"], gt["y"], gt["z"]], axis=1)
    h = -p[:, 2]
    t_st = st["timestamp"] * 1e-6
    nav, arm = st["nav_state"].astype(int), st["arming_state"].astype(int)
    t_end = float(max(t_gt[-1], t_st[-1]))
    modes = [name for _t, name in _mode_changes(st)]

    def in_intervals(ivs: list[tuple[float, float]]) -> np.ndarray:
        m = np.zeros(len(t_gt), bool)
        for a, b in ivs:
            m |= (t_gt >= a) & (t_gt < b)
        return m

    off_iv = _intervals(t_st, nav == NAV_OFFBOARD, t_end)
    armed_iv = _intervals(t_st, arm == ARMED, t_end)
    in_armed = in_intervals(armed_iv)
    in_off = in_intervals(off_iv) & in_armed  # PX4 may switch to OFFBOARD by itself once disarmed
    dt = np.diff(t_gt, append=t_gt[-1])
    offboard_s = float(dt[in_off].sum())
    on_ground = float(dt[in_off & (h < ON_GROUND_M)].sum())
    clearance = min((world.distance(pi) for pi in p[in_armed]), default=math.inf)

    after, fs_delay = _after_offboard(ulog, nav, t_st, off_iv, t_end)
    return Px4Verdict(
        log=str(path),
        offboard_s=offboard_s,
        offboard_min_true_height_m=float(h[in_off].min()) if in_off.any() else math.nan,
        on_ground_offboard_s=on_ground,
        min_clearance_m=float(clearance),
        max_true_height_m=float(h.max()),
        height_estimate_offset_at_arming_m=_height_offset(ulog, armed_iv, t_gt, h),
        modes=modes,
        mode_after_offboard=after,
        failsafe_after_last_setpoint_s=fs_delay,
        ended_disarmed=bool(arm[-1] != ARMED),
        final_true_xy_m=(float(p[-1, 0]), float(p[-1, 1])),
        land_detect_s=_land_detect_s(ulog, armed_iv, in_armed, t_gt, h, t_end),
        rate_lag_ms=_rate_lag_ms(ulog, off_iv),
    )


Intervals = list[tuple[float, float]]


def _height_offset(ulog: Any, armed_iv: Intervals, t_gt: np.ndarray, h: np.ndarray) -> float:
    """PX4's height estimate less the true height at arming, m (what the mission frame removes)."""
    est = _topic(ulog, "vehicle_local_position")
    if est is None or not armed_iv:
        return math.nan
    t0 = armed_iv[0][0]
    i_e = int(np.searchsorted(est["timestamp"] * 1e-6, t0))
    i_g = int(np.searchsorted(t_gt, t0))
    return float(-est["z"][i_e] - h[i_g]) if i_e < len(est["z"]) and i_g < len(h) else math.nan


def _after_offboard(ulog: Any, nav: np.ndarray, t_st: np.ndarray, off_iv: Intervals, t_end: float) -> tuple[str, float]:
    """The mode after the first offboard interval, and the seconds from the last rates setpoint
    in it to its end (PX4's offboard-loss failsafe delay when the setpoints stopped)."""
    if not off_iv:
        return "none", math.nan
    a, b = off_iv[0]
    later = nav[t_st >= b]
    after = NAV_NAMES.get(int(later[0]), str(int(later[0]))) if len(later) else "none"
    rs = _topic(ulog, "vehicle_rates_setpoint")
    if rs is None or b >= t_end:
        return after, math.nan
    t_rs = rs["timestamp"] * 1e-6
    last = t_rs[(t_rs >= a) & (t_rs <= b)]
    return after, float(b - last[-1]) if len(last) else math.nan


def _land_detect_s(
    ulog: Any, armed_iv: Intervals, in_armed: np.ndarray, t_gt: np.ndarray, h: np.ndarray, t_end: float
) -> float:
    """From the true touchdown (the last time the truth comes down through ON_GROUND_M while
    armed) to PX4's disarm, s."""
    if _topic(ulog, "vehicle_land_detected") is None or not armed_iv:
        return math.nan
    down = np.nonzero(in_armed & (h < ON_GROUND_M))[0]
    t_disarm = armed_iv[-1][1]
    airborne = np.nonzero(in_armed & (h >= ON_GROUND_M))[0]
    if not len(down) or t_disarm >= t_end or not len(airborne):
        return math.nan
    return float(t_disarm - t_gt[airborne[-1]])


def _rate_lag_ms(ulog: Any, off_iv: Intervals) -> float:
    """The delay from PX4's rates setpoint to SIH's true body rates (roll, pitch mean) in the
    first offboard interval, ms (the lag that fits best, 2 ms steps)."""
    rs = _topic(ulog, "vehicle_rates_setpoint")
    av = _topic(ulog, "vehicle_angular_velocity_groundtruth")
    if not off_iv or rs is None or av is None:
        return math.nan
    a, b = off_iv[0]
    grid = np.arange(a + 1.0, b - 1.0, 0.002)
    if len(grid) <= 500:
        return math.nan
    lags = []
    for sp_key, av_key in (("roll", "xyz[0]"), ("pitch", "xyz[1]")):
        sp = np.interp(grid, rs["timestamp"] * 1e-6, rs[sp_key])
        act = np.interp(grid, av["timestamp"] * 1e-6, av[av_key])
        errs = [float(np.mean((sp[: len(sp) - k] - act[k:]) ** 2)) for k in range(100)]
        lags.append(2.0 * int(np.argmin(errs)))
    return float(np.mean(lags))


def modes_and_true_height(path: str | Path) -> tuple[list[tuple[float, str]], np.ndarray, np.ndarray]:
    """PX4's mode changes ``[(t s, name)]`` (:data:`NAV_NAMES`) and SIH's true height above the
    ground (t (n,) s, h (n,) m) from the ULog at ``path``; times are PX4's (s since its boot)."""
    _ulog, gt, st = _sih_log(path)
    return _mode_changes(st), gt["timestamp"] * 1e-6, -np.asarray(gt["z"], dtype=float)


def newest_ulog(build: str | Path, after_unix_s: float = 0.0) -> Path | None:
    """The newest ``.ulg`` under ``build/rootfs/log`` written after ``after_unix_s``."""
    logs = [p for p in Path(build, "rootfs", "log").rglob("*.ulg") if p.stat().st_mtime >= after_unix_s]
    return max(logs, key=lambda p: p.stat().st_mtime) if logs else None
