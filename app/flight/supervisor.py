"""Staleness and fallback policy, as pure functions (the clock is passed in).

Every control step the runtime asks :func:`decide` what to do with the inputs it has. The
answer is one of:

- ``NORMAL``: fly the NMPC's solution.
- ``BRIDGE``: the NMPC failed this step, or the state estimate is late (older than
  ``state_max_age_s``, younger than ``state_stop_age_s``); fly the previous solution,
  shifted in time, for at most ``nmpc_fail_steps`` failed steps.
- ``BRAKE``: brake to a hover where the vehicle can stop, still under the NMPC with the
  last known obstacles constrained (perception stale past ``perception_hover_age_s``, or the
  mission asked for it); if the NMPC itself keeps failing, the optimiser-free
  :class:`~app.core.control.fallback.BrakeController` brakes instead (``BRAKE_FALLBACK``).
- ``LAND``: perception stale past ``perception_land_age_s``, the vehicle held on the
  ground while rnav commands a climb (:class:`GroundWatch`), or its thrust lost in the air
  (it needs more than ``thrust_loss_ratio`` times the autopilot's hover thrust:
  :class:`~app.core.control.hover.ThrustWatch`): hand over to the autopilot's landing.
- ``STOP``: stop commanding at once, because rnav cannot command safely (state estimate
  stale or not finite, autopilot link lost) or must not (the pilot switched mode): the
  autopilot's own logic (hold, its offboard-loss failsafe, the pilot) takes over; the
  runtime then lands unless the mode is no longer rnav's (a pilot's, the autopilot's failsafe).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from app.flight.controllers import ControlResult


class Action(str, enum.Enum):
    NORMAL = "normal"
    BRIDGE = "bridge"
    BRAKE = "brake"
    BRAKE_FALLBACK = "brake_fallback"
    LAND = "land"
    STOP = "stop"


@dataclass(frozen=True)
class Limits:
    """Thresholds (s or steps), from :class:`app.settings.RuntimeSettings`."""

    state_max_age_s: float = 0.05
    state_stop_age_s: float = 0.2
    perception_hover_age_s: float = 0.25
    perception_land_age_s: float = 2.0
    nmpc_fail_steps: int = 10
    max_state_jump_m: float = 2.0
    ground_contact_s: float = 1.0
    thrust_loss_ratio: float = 2.0


@dataclass(frozen=True)
class Inputs:
    """What the runtime knows at time ``now_s``.

    Attributes
    ----------
    now_s : current time, s.
    state_t_s : time stamp of the newest state estimate (None: never received).
    state_finite : the newest estimate has no NaN or inf.
    state_jump_m : distance between the newest estimate and the prediction from the previous one, m.
    perception_t_s : time stamp of the frame behind the newest risk points (None: never).
    nmpc_ok : the NMPC's latest step succeeded.
    nmpc_fail_streak : consecutive failed NMPC steps, including this one.
    link_ok : the autopilot's heartbeat is current.
    pilot_override : the flight mode was changed by someone else while rnav was in control.
    brake_requested : the mission (abort, no progress) asks to brake.
    grounded_s : how long the vehicle has been held on the ground while rnav commands a
        climb (:class:`GroundWatch`), s.
    thrust_needed_ratio : the hover thrust the vehicle needs over the autopilot's
        (:class:`~app.core.control.hover.ThrustWatch`; NaN: not measured now).
    """

    now_s: float
    state_t_s: float | None
    state_finite: bool
    state_jump_m: float
    perception_t_s: float | None
    nmpc_ok: bool
    nmpc_fail_streak: int
    link_ok: bool = True
    pilot_override: bool = False
    brake_requested: bool = False
    grounded_s: float = 0.0
    thrust_needed_ratio: float = math.nan


@dataclass(frozen=True)
class Decision:
    action: Action
    reasons: tuple[str, ...] = ()


def age(now_s: float, t_s: float | None) -> float:
    return math.inf if t_s is None else now_s - t_s


def decide(inp: Inputs, lim: Limits) -> Decision:
    """The action for this control step and why (most severe first)."""
    if inp.pilot_override:
        return Decision(Action.STOP, ("flight mode changed by the pilot",))
    if not inp.link_ok:
        return Decision(Action.STOP, ("autopilot link lost",))
    s_age = age(inp.now_s, inp.state_t_s)
    if s_age > lim.state_stop_age_s:
        return Decision(Action.STOP, (f"state estimate {s_age * 1e3:.0f} ms old",))
    if not inp.state_finite:
        return Decision(Action.STOP, ("state estimate not finite",))
    if inp.state_jump_m > lim.max_state_jump_m:
        return Decision(Action.STOP, (f"state estimate jumped {inp.state_jump_m:.1f} m",))
    if s_age > lim.state_max_age_s:
        # A late estimate (a busy core, a delayed packet): fly the previous solution until
        # a fresh one comes; only an estimate older than state_stop_age_s stops commanding.
        return Decision(Action.BRIDGE, (f"state estimate {s_age * 1e3:.0f} ms old",))
    if inp.grounded_s > lim.ground_contact_s:
        return Decision(Action.LAND, (f"on the ground for {inp.grounded_s:.1f} s while commanding a climb",))
    if inp.thrust_needed_ratio > lim.thrust_loss_ratio:  # NaN (not measured) never lands
        return Decision(
            Action.LAND,
            (f"thrust lost: hovering needs {inp.thrust_needed_ratio:.1f} x the autopilot's hover thrust",),
        )
    p_age = age(inp.now_s, inp.perception_t_s)
    if p_age > lim.perception_land_age_s:
        return Decision(Action.LAND, (f"no perception for {p_age:.1f} s",))
    reasons: list[str] = []
    brake = inp.brake_requested
    if inp.brake_requested:
        reasons.append("mission asked to brake")
    if p_age > lim.perception_hover_age_s:
        brake = True
        reasons.append(f"perception {p_age * 1e3:.0f} ms old")
    if not inp.nmpc_ok:
        if inp.nmpc_fail_streak > lim.nmpc_fail_steps:
            return Decision(Action.BRAKE_FALLBACK, (*reasons, f"NMPC failed {inp.nmpc_fail_streak} steps"))
        return Decision(Action.BRIDGE, (*reasons, "NMPC step failed"))
    if brake:
        return Decision(Action.BRAKE, tuple(reasons))
    return Decision(Action.NORMAL)


@dataclass
class GroundWatch:
    """Notices the vehicle held on the ground while rnav commands it to climb.

    A vehicle on its side in the grass, pinned under a branch or with a failing motor does not
    rise however hard it is asked: against PX4 SIH one lay on the ground for 19 s at full
    thrust, its rates swinging between the limits, while the NMPC kept commanding (the
    estimate at the floor). The autopilot's own land detector does not see it (it wants low
    thrust). Held means: the estimate lower than ``height_m`` above the take-off ground (over
    the ground barrier's floor: PX4 SIH's estimate read 0.4-0.6 m with the vehicle on the ground),
    rising slower than ``v_up_m_s``, and the last collective thrust sent at least
    ``thrust_ratio`` times the hover thrust (a climb of at least ``(thrust_ratio - 1) g`` asked
    for). :meth:`update` answers how long that has lasted; the supervisor lands once it
    exceeds :attr:`Limits.ground_contact_s`.
    """

    height_m: float = 0.6
    thrust_ratio: float = 1.25
    v_up_m_s: float = 0.3
    since_s: float | None = None

    def update(self, now_s: float, height_m: float, v_up_m_s: float, thrust_ratio: float) -> float:
        """``height_m`` above the take-off ground and ``v_up_m_s`` (up positive) from the
        estimate, ``thrust_ratio`` the last thrust sent over the hover thrust (NaN: none sent):
        seconds held so far (0 when not held)."""
        held = self.low(height_m) and v_up_m_s < self.v_up_m_s and thrust_ratio >= self.thrust_ratio
        if not held:
            self.since_s = None
            return 0.0
        if self.since_s is None:
            self.since_s = now_s
        return now_s - self.since_s

    def low(self, height_m: float) -> bool:
        """``height_m`` (above the take-off ground) is low enough for the vehicle to be on the ground."""
        return height_m < self.height_m

    def reset(self) -> None:
        self.since_s = None


def vet(result: ControlResult, took_ms: float, late_ms: float) -> ControlResult:
    """A solved step is refused (``QP_FAILED``: bridged like a failed one) when it came too
    late to fly (``took_ms`` over ``late_ms``; over the budget it only counts) or its plan is
    not finite."""
    if not result.ok:
        return result
    if took_ms > late_ms:
        return result.failed()
    plan = result.plan
    if plan is not None and not (np.isfinite(plan.u0).all() and np.isfinite(plan.x_pred).all()):
        return result.failed()
    return result


@dataclass(frozen=True)
class MissionLimits:
    """The mission-level rules (s, m), from :class:`app.settings.RuntimeSettings` and the mission."""

    goal_blocked_s: float
    no_progress_s: float
    time_limit_s: float
    r_safe_m: float
    goal_radius_m: float
    progress_m: float = 0.5
    goal_blocked_frames: int = 3


@dataclass(frozen=True)
class Verdict:
    """The mission cannot go on: ``kind`` (a fault kind) and why."""

    kind: str
    detail: str
    unsafe: bool  # the mission is unsafe to fly (hold, then unsafe_mission_action); else: abort and land


@dataclass
class GoalProgress:
    """How the flight approaches its goal (mission frame, NED, m; times in s), updated each control step."""

    goal_m: np.ndarray
    best_dist_m: float = math.inf
    best_t_s: float = 0.0
    blocked_since_s: float | None = None
    reached: bool = False
    t_reached_s: float = math.nan

    def update(
        self,
        now_s: float,
        p_m: np.ndarray,
        points_m: np.ndarray,
        flying: bool,
        lim: MissionLimits,
        frames_seeing: Callable[[np.ndarray, float, float], int] | None = None,
    ) -> None:
        """One control step: ``p_m`` (3,) the vehicle, ``points_m`` (K, 3) the constrained risk
        points (NED, m). The goal counts as blocked while a point lies within r_safe of it and
        (given ``frames_seeing(q, r, t)``, :meth:`RiskMemory.frames_seeing`) at least
        ``lim.goal_blocked_frames`` frames saw one there: a single frame's phantom, kept by
        the memory for seconds, must not end a mission."""
        d = float(np.linalg.norm(p_m - self.goal_m))
        if d < self.best_dist_m - lim.progress_m:
            self.best_dist_m, self.best_t_s = d, now_s
        if flying and d < lim.goal_radius_m:
            if not self.reached:
                self.t_reached_s = now_s
            self.reached = True
        blocked = goal_blocked(self.goal_m, points_m, lim.r_safe_m) and (
            frames_seeing is None or frames_seeing(self.goal_m, lim.r_safe_m, now_s) >= lim.goal_blocked_frames
        )
        if blocked:
            if self.blocked_since_s is None:
                self.blocked_since_s = now_s
        else:
            self.blocked_since_s = None


def mission_verdict(now_s: float, t_fly_s: float, prog: GoalProgress, lim: MissionLimits) -> Verdict | None:
    """Whether the mission in flight (since ``t_fly_s``) must end short of its goal, and why."""
    if prog.blocked_since_s is not None and now_s - prog.blocked_since_s > lim.goal_blocked_s:
        return Verdict(
            "goal_blocked", f"the goal is within r_safe ({lim.r_safe_m:.2f} m) of an obstacle: unreachable", True
        )
    if now_s - prog.best_t_s > lim.no_progress_s:
        return Verdict("no_progress", f"no progress towards the goal for {lim.no_progress_s:.0f} s", True)
    if now_s - t_fly_s > lim.time_limit_s:
        return Verdict("time_limit", f"mission time limit {lim.time_limit_s:.0f} s", False)
    return None


def goal_blocked(goal_m: np.ndarray, points_m: np.ndarray, r_safe_m: float) -> bool:
    """True when a risk point lies within ``r_safe_m`` of the goal: the CBF forbids being at
    the goal, so the mission cannot end there (a goal inside or against an obstacle).

    ``goal_m`` (3,) and ``points_m`` (K, 3) in the world frame (NED, m).
    """
    if len(points_m) == 0:
        return False
    return bool(np.min(np.sum((points_m - goal_m[None, :]) ** 2, axis=1)) < r_safe_m**2)
