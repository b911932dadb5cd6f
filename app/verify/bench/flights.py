"""``rnav bench flights``: closed-loop success rate against speed and clutter, against baselines.

Every flight is a full simulated mission (take-off, offboard, avoidance, hold at the goal)
in lock-step virtual time, so its outcome depends only on its spec: world type, seed (the
world, the sensor noise, the network's distortion, the wind), cruise speed, controller and
condition. Flights run in worker processes; each finished flight is appended to
``flights.jsonl`` in the output folder, and a rerun skips what is already there (resume).

Success: the goal (1 m radius) reached within the time limit (2 L / v + 20 s) without
touching an obstacle or the ground. A flight stops at its first obstacle contact. Each failed
flight has one cause (:data:`CAUSES`). Courses grow with speed above 5 m/s
(:func:`goal_distance_m`), so that "10 m/s" is flown at 10 m/s.
"""

from __future__ import annotations

import json
import math
import os
import time
import zlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app import __version__
from app.records.summary import FlightSummary
from app.verify.bench.common import machine, table, write_json
from app.verify.bench.engine import check_engine, map_unordered

STATIC_WORLD_TYPES = ("forest_sparse", "forest_medium", "forest_dense", "poles", "soccer_goal", "indoor")
#: Moving obstacles (#19): people of 0.25-0.3 m radius crossing the line at 1-1.5 m/s, timed
#: to meet the vehicle; a sphere flying at it along the line at 2-3 m/s. Not in the default
#: grid (``--only world_types=dynamic_crossing,dynamic_oncoming``).
DYNAMIC_WORLD_TYPES = ("dynamic_crossing", "dynamic_oncoming")
#: A wall across the line (#14: rnav flew into walls wider than ~3 m): 2-8 m wide, 6 m tall,
#: 0.2-0.4 m thick, 8-14 m ahead, its centre up to 1.5 m beside the line (the line at least
#: 0.5 m inside its ends), turned up to 20 deg.
#: A mission it stops (no progress, goal blocked) is safe but a false abort (there is a way
#: round); flying into it is a collision. Not in the default grid (``--only world_types=wall``).
WALL_WORLD_TYPES = ("wall",)
WORLD_TYPES = (*STATIC_WORLD_TYPES, *DYNAMIC_WORLD_TYPES, *WALL_WORLD_TYPES)
FOREST_DENSITY = {"forest_sparse": 0.05, "forest_medium": 0.1, "forest_dense": 0.2}
SPEEDS = (1.0, 3.0, 5.0, 7.0, 10.0)
CONTROLLERS = ("rnav", "rnav_fixed_weights", "rnav_static", "cbf_qp", "tracking")
#: The default grid's: ``rnav_static`` (velocities ignored) matters in the dynamic worlds only
#: (``--only world_types=dynamic_crossing,dynamic_oncoming controllers=rnav,rnav_static,cbf_qp``).
GRID_CONTROLLERS = ("rnav", "rnav_fixed_weights", "cbf_qp", "tracking")
#: nominal: the ideal simulator; realistic: ``sim.realism: realistic`` (the estimate, the camera
#: link, the plant's errors, wind: sitl.settings.REALISTIC, drawn per seed); the ablations, each
#: realistic without one of rnav's compensations (:data:`ABLATIONS`); wind_mass, no_net as named.
CONDITIONS = (
    "nominal",
    "realistic",
    "realistic_no_hte",
    "realistic_no_dist",
    "realistic_no_latency",
    "realistic_no_comp",
    "wind_mass",
    "no_net",
)
#: The realistic ablations: the settings each turns off. no_hte: the online hover-thrust estimate;
#: no_dist: the external-acceleration estimate (offset-free tracking); no_latency: the latency
#: compensation (the plan starts from the estimate as it is, not predicted to when the setpoint
#: acts); no_comp: all three.
ABLATIONS: dict[str, dict[str, Any]] = {
    "realistic_no_hte": {"vehicle": {"hover_estimate": {"enabled": False}}},
    "realistic_no_dist": {"vehicle": {"disturbance_estimate": {"enabled": False}}},
    "realistic_no_latency": {"vehicle": {"setpoint_latency_s": 0.0, "estimate_delay_s": 0.0}},
    "realistic_no_comp": {
        "vehicle": {
            "hover_estimate": {"enabled": False},
            "disturbance_estimate": {"enabled": False},
            "setpoint_latency_s": 0.0,
            "estimate_delay_s": 0.0,
        }
    },
}
#: The conditions flown for every world type and controller.
FULL_CONDITIONS = ("nominal", "realistic")
ALTITUDE_M = 1.5


@dataclass(frozen=True)
class FlightSpec:
    """One benchmark flight."""

    world_type: str
    speed_m_s: float
    controller: str
    condition: str
    seed: int

    @property
    def key(self) -> str:
        return f"{self.world_type}/{self.speed_m_s:g}/{self.controller}/{self.condition}/{self.seed}"


@dataclass(frozen=True)
class Grid:
    """Which flights to fly. Conditions other than :data:`FULL_CONDITIONS` are flown on
    ``condition_worlds`` by ``condition_controllers`` only (the full product would multiply the run)."""

    world_types: tuple[str, ...] = STATIC_WORLD_TYPES
    speeds: tuple[float, ...] = SPEEDS
    controllers: tuple[str, ...] = GRID_CONTROLLERS
    conditions: tuple[str, ...] = CONDITIONS
    seeds: tuple[int, ...] = (0, 1, 2)
    condition_worlds: tuple[str, ...] = ("forest_medium",)
    condition_controllers: tuple[str, ...] = ("rnav", "cbf_qp")

    def specs(self) -> list[FlightSpec]:
        out = []
        for cond in self.conditions:
            full = cond in FULL_CONDITIONS
            worlds = self.world_types if full else [w for w in self.world_types if w in self.condition_worlds]
            ctrls = self.controllers if full else [c for c in self.controllers if c in self.condition_controllers]
            for w in worlds:
                for v in self.speeds:
                    for c in ctrls:
                        for seed in self.seeds:
                            out.append(FlightSpec(w, float(v), c, cond, int(seed)))
        return out


QUICK = Grid(
    world_types=("forest_medium",),
    speeds=(3.0, 7.0),
    controllers=("rnav", "cbf_qp", "tracking"),
    conditions=("nominal",),
    seeds=(0,),
)


# --------------------------------------------------------------------------- scenarios
#: Up to this cruise speed the goal is 30-40 m away; faster, the course grows in proportion,
#: so that the vehicle cruises at the commanded speed through obstacles (60-80 m at 10 m/s).
COURSE_SPEED_M_S = 5.0


def goal_distance_m(world_type: str, seed: int, speed_m_s: float = COURSE_SPEED_M_S) -> float:
    """Start-to-goal distance, m: 30-40 m fixed by (world type, seed); in the generated worlds
    (forests, poles) times max(1, v / 5 m/s). The shipped worlds (soccer goal, indoor) keep theirs."""
    rng = np.random.default_rng([seed, zlib.crc32(world_type.encode())])
    grow = max(1.0, speed_m_s / COURSE_SPEED_M_S) if world_type in (*FOREST_DENSITY, "poles") else 1.0
    return float(rng.uniform(30.0, 40.0)) * grow


def scenario(world_type: str, seed: int, speed_m_s: float = COURSE_SPEED_M_S) -> tuple[Any, np.ndarray]:
    """(World, goal NED (3,)) of a benchmark flight at ``speed_m_s``; the take-off is at the origin."""
    from sitl.world import build_world

    wf, goal = scenario_file(world_type, seed, speed_m_s)
    return build_world(wf), goal


def scenario_file(world_type: str, seed: int, speed_m_s: float = COURSE_SPEED_M_S) -> tuple[Any, np.ndarray]:
    """(WorldFile, goal NED (3,)): the world as a file model (generators unexpanded)."""
    from sitl.world import Box, Cylinder, Forest, Region, WorldFile, load_world_file

    L = goal_distance_m(world_type, seed, speed_m_s)
    goal = np.array([L, 0.0, -ALTITUDE_M])
    if world_type in FOREST_DENSITY:
        wf = WorldFile(
            name=f"{world_type}-{seed}",
            obstacles=[
                Forest(
                    type="forest",
                    seed=seed,
                    density_per_m2=FOREST_DENSITY[world_type],
                    radius_m=(0.1, 0.4),
                    region=Region(north_m=(4.0, L - 3.0), east_m=(-10.0, 10.0)),
                    height_m=6.0,
                    min_gap_m=1.2,
                    keep_clear=[(0.0, 0.0, 3.0), (L, 0.0, 2.5)],
                )
            ],
        )
    elif world_type == "poles":
        # A pole field on the straight line: the vehicle must weave.
        rng = np.random.default_rng([seed, 7])
        poles = []
        n = 5.0
        while n < L - 4.0:
            e = float(np.clip(rng.normal(0.0, 1.0), -2.5, 2.5))
            r = float(rng.uniform(0.15, 0.3))
            poles.append(Cylinder(type="cylinder", north_m=n, east_m=e, radius_m=r, height_m=5.0))
            n += float(rng.uniform(3.0, 5.0))
        wf = WorldFile(name=f"poles-{seed}", obstacles=poles)  # type: ignore[arg-type]
    elif world_type in ("soccer_goal", "indoor"):
        wf = load_world_file(world_type)
    elif world_type in DYNAMIC_WORLD_TYPES:
        wf = _dynamic_world(world_type, seed, L, speed_m_s)
    elif world_type == "wall":
        rng = np.random.default_rng([seed, zlib.crc32(world_type.encode())])
        size = (float(rng.uniform(0.2, 0.4)), float(rng.uniform(2.0, 8.0)), 6.0)
        north = float(rng.uniform(8.0, 14.0))
        # Off the line by up to 1.5 m, but across it by 0.5 m at least.
        east = float(rng.uniform(-1.0, 1.0)) * min(1.5, size[1] / 2 - 0.5)
        wall = Box(
            type="box",
            north_m=north,
            east_m=east,
            down_m=-3.0,
            size_m=size,
            yaw_deg=float(rng.uniform(-20.0, 20.0)),
        )
        wf = WorldFile(name=f"wall-{seed}", obstacles=[wall])  # type: ignore[list-item]
    else:
        raise ValueError(f"unknown world type {world_type!r}; one of {', '.join(WORLD_TYPES)}")
    return wf, goal


#: When a benchmark flight is under way at cruise, roughly (s of simulation time): take-off
#: and the start of offboard take ~1.5 s lock-step, the reference's acceleration ~1 s more.
FLYING_AT_S = 2.5


def _dynamic_world(world_type: str, seed: int, L: float, speed_m_s: float) -> Any:
    """The seeded moving-obstacle worlds (where, when, how fast), timed to meet a vehicle
    that flies the line at ``speed_m_s``: each obstacle reaches the line within +-1 s of when
    the vehicle would pass there at cruise (so the meeting is up to the avoidance)."""
    from sitl.motion import LinearMotion
    from sitl.world import Cylinder, Sphere, WorldFile

    rng = np.random.default_rng([seed, zlib.crc32(world_type.encode())])
    obstacles: list[Any] = []
    if world_type == "dynamic_crossing":
        n = float(rng.uniform(8.0, 12.0))
        while n < L - 6.0:
            speed = float(rng.uniform(1.0, 1.5))
            side = 1.0 if rng.random() < 0.5 else -1.0
            t_cross = FLYING_AT_S + n / speed_m_s + float(rng.uniform(-1.0, 1.0))
            lead = float(rng.uniform(3.0, 5.0))  # walking this long before it reaches the line
            start = max(t_cross - lead, 0.0)
            e0 = side * speed * (t_cross - start)
            motion = LinearMotion(type="linear", velocity_m_s=(0.0, -side * speed, 0.0), start_s=start)
            r = float(rng.uniform(0.25, 0.3))
            obstacles.append(Cylinder(type="cylinder", north_m=n, east_m=e0, radius_m=r, height_m=1.8, motion=motion))
            n += float(rng.uniform(7.0, 11.0))
    else:  # dynamic_oncoming: a sphere flying at the vehicle along the line
        speed = float(rng.uniform(2.0, 3.0))
        n0 = L - 4.0
        t_meet = FLYING_AT_S + float(rng.uniform(0.3, 0.6)) * L / speed_m_s  # somewhere mid-course
        # it starts so that it is where the vehicle will be at t_meet
        n_meet = max(5.0, (t_meet - FLYING_AT_S) * speed_m_s)
        start = max(t_meet - (n0 - n_meet) / speed, 0.0)
        e = float(rng.uniform(-0.3, 0.3))
        d = -ALTITUDE_M + float(rng.uniform(-0.3, 0.3))
        motion = LinearMotion(type="linear", velocity_m_s=(-speed, 0.0, 0.0), start_s=start)
        r = float(rng.uniform(0.3, 0.4))
        obstacles.append(Sphere(type="sphere", north_m=n0, east_m=e, down_m=d, radius_m=r, motion=motion))
    return WorldFile(name=f"{world_type}-{seed}", obstacles=obstacles)


def settings_for(spec: FlightSpec, base: Any) -> Any:
    """The settings of one flight: the controller and the condition as overrides of ``base``."""
    over: dict[str, Any] = {}

    def put(section: str, key: str, value: Any) -> None:
        over.setdefault(section, {})[key] = value

    if spec.controller == "rnav_fixed_weights":
        put("nmpc", "adaptive_weights", False)
    elif spec.controller == "rnav_static":  # every risk point static: the method before #19
        put("perception", "track_motion", False)
    elif spec.controller in ("cbf_qp", "tracking"):
        put("runtime", "controller", spec.controller)
    elif spec.controller != "rnav":
        raise ValueError(f"unknown controller {spec.controller!r}; one of {', '.join(CONTROLLERS)}")
    if spec.condition == "wind_mass":
        put("sim", "wind_gust_std_m_s", 1.5)
        put("sim", "wind_mean_m_s", [0.0, 1.0, 0.0])
        # rnav's model 10 % heavier or lighter than the vehicle really is.
        put("sim", "plant_mass_scale", 1 / 1.1 if spec.seed % 2 == 0 else 1 / 0.9)
    elif spec.condition == "realistic" or spec.condition in ABLATIONS:
        put("sim", "realism", "realistic")
        for section, values in ABLATIONS.get(spec.condition, {}).items():
            for key, value in values.items():
                put(section, key, value)
    elif spec.condition == "no_net":
        over.setdefault("perception", {})["depth_net"] = {"backend": "none"}
    elif spec.condition != "nominal":
        raise ValueError(f"unknown condition {spec.condition!r}; one of {', '.join(CONDITIONS)}")
    return base.with_overrides(over) if over else base


def mission_for(spec: FlightSpec, goal: np.ndarray) -> Any:
    from app.mission import Mission

    L = float(np.linalg.norm(goal[:2]))
    return Mission.model_validate(
        {
            "name": f"bench-{spec.world_type}",
            "takeoff_altitude_m": ALTITUDE_M,
            "cruise_speed_m_s": spec.speed_m_s,
            "waypoints": [{"north_m": float(goal[0]), "east_m": float(goal[1]), "down_m": float(goal[2])}],
            "end": "hold",
            "time_limit_s": 2.0 * L / spec.speed_m_s + 20.0,
        }
    )


# --------------------------------------------------------------------------- one flight
_NMPC_CACHE: dict[str, Any] = {}


def flight_inputs(spec: FlightSpec, base_config: str = "sim") -> tuple[Any, Any, Any, np.ndarray]:
    """(settings, mission, world, goal NED m (3,)) of one benchmark flight."""
    from app.settings import load_settings

    settings = settings_for(spec, load_settings(base_config))
    world, goal = scenario(spec.world_type, spec.seed, spec.speed_m_s)
    return settings, mission_for(spec, goal), world, goal


def fly_one(spec: FlightSpec, base_config: str = "sim") -> dict[str, Any]:
    """Fly one benchmark flight in this process; returns its JSON-ready result."""
    from app.flight.runtime import build_nmpc
    from app.simulate import fly_simulated

    t0 = time.perf_counter()
    settings, mission, world, goal = flight_inputs(spec, base_config)
    nkey = json.dumps([settings.nmpc.model_dump(mode="json"), settings.vehicle.model_dump(mode="json")], sort_keys=True)
    if nkey not in _NMPC_CACHE:
        _NMPC_CACHE[nkey] = build_nmpc(settings)
    res = fly_simulated(
        settings,
        mission,
        world,
        seed=spec.seed,
        nmpc=_NMPC_CACHE[nkey],
        mission_label=mission.name,
        world_label=world.name,
        stop_on_collision=True,
    )
    s = res.summary
    cause = failure_cause(s)
    return {
        **asdict(spec),
        "key": spec.key,
        "success": cause == "none",
        "cause": cause,
        "collided": cause in ("ground", "obstacle"),
        "timeout": cause == "timeout",
        "ground_contact_s": _num(s.ground_contact_s),
        "min_height_m": _num(s.min_height_m),
        "achieved_speed_m_s": _num(s.achieved_speed_m_s),
        "risk_point_precision": _num(s.risk_point_precision),
        "moving_point_steps": s.moving_point_steps,
        "false_abort": bool(s.false_abort),
        "min_clearance_m": _num(s.min_clearance_m),
        "ground_impact_m_s": _num(s.ground_impact_m_s),
        "time_to_goal_s": _num(s.time_to_goal_s),
        "cbf_negative_fraction": _num(s.cbf_negative_fraction),
        "min_cbf": _num(s.min_cbf),
        "solve_ms_median": _num(s.nmpc_ms.median),
        "solve_ms_p95": _num(s.nmpc_ms.p95),
        "solve_ms_max": _num(s.nmpc_ms.max),
        "nmpc_failed_steps": s.nmpc_failed_steps,
        "max_speed_m_s": _num(s.max_speed_m_s),
        "mission_state": s.mission_state,
        "mission_reason": s.mission_reason,
        "faults": s.faults,
        "goal_distance_m": float(np.linalg.norm(goal[:2])),
        "obstacles": world.n_obstacles,
        "sim_time_s": _num(s.sim_time_s),
        "wall_s": time.perf_counter() - t0,
    }


#: Why a flight failed, one cause each (the first that applies): ``ground`` (touched the
#: ground while rnav flew, or crashed into it), ``obstacle`` (contact with an obstacle),
#: ``false_abort`` (aborted as unsafe where the truth shows a free way), ``abort`` (any other
#: stop before the goal), ``timeout`` (still short of the goal at the time limit).
CAUSES = ("none", "ground", "obstacle", "false_abort", "abort", "timeout")


def failure_cause(s: FlightSummary) -> str:
    """The flight's failure cause (one of :data:`CAUSES`) from its summary."""
    if s.ground_impact or s.ground_contact_s > 0.0:
        return "ground"
    if s.obstacle_collision or s.collided:
        return "obstacle"
    if s.reached_goal:
        return "none"
    if s.false_abort:
        return "false_abort"
    if s.mission_state == "aborted" and "time_limit" not in s.faults:
        return "abort"
    return "timeout"


def _num(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _run_one(spec_d: dict[str, Any], base_config: str) -> dict[str, Any]:
    spec = FlightSpec(**spec_d)
    try:
        return fly_one(spec, base_config)
    except Exception as e:  # a crash is a result too: reported, never silently dropped
        return {**spec_d, "key": spec.key, "success": False, "collided": False, "timeout": False, "crash": repr(e)}


# --------------------------------------------------------------------------- the run
def load_done(path: Path) -> dict[str, dict[str, Any]]:
    done: dict[str, dict[str, Any]] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except ValueError:
                continue  # a line cut by an interrupted run: that flight is flown again
            if "key" in r and "crash" not in r:
                done[r["key"]] = r
    return done


def fly_all(
    specs: Sequence[FlightSpec],
    out_dir: Path,
    workers: int,
    base_config: str = "sim",
    progress: bool = True,
    engine: str = "local",
    address: str | None = None,
) -> list[dict[str, Any]]:
    """Fly every spec not already in ``out_dir/flights.jsonl`` on ``engine`` (``local`` or
    ``ray``, :mod:`app.verify.bench.engine`), appending each result as it ends; returns the
    results of all specs, in their order."""
    out_dir.mkdir(parents=True, exist_ok=True)
    jsonl = out_dir / "flights.jsonl"
    done = load_done(jsonl)
    todo = [s for s in specs if s.key not in done]
    if done:
        print(f"resuming: {len(specs) - len(todo)} of {len(specs)} flights already in {jsonl}")
    results = {k: v for k, v in done.items()}
    if todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), unit="flight", disable=not progress, dynamic_ncols=True)
        ok = 0
        with jsonl.open("a") as f:
            jobs = [(asdict(s), base_config) for s in todo]

            for _i, r in map_unordered(_run_one, jobs, workers, engine, address):
                ok += _record(f, r, results, bar, ok)
        bar.close()
    return [results[s.key] for s in specs if s.key in results]


def _record(f: Any, r: dict[str, Any], results: dict[str, dict[str, Any]], bar: Any, ok: int) -> int:
    f.write(json.dumps(r) + "\n")
    f.flush()
    results[r["key"]] = r
    bar.update(1)
    bar.set_postfix_str(f"ok {ok + int(r['success'])}/{bar.n} last {r['key']}")
    return int(r["success"])


def cells(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (world type, speed, controller, condition): rates and distributions."""
    groups: dict[tuple[str, float, str, str], list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["world_type"], r["speed_m_s"], r["controller"], r["condition"]), []).append(r)
    out = []
    for (w, v, c, cond), rs in sorted(groups.items(), key=lambda kv: _order(kv[0])):
        n = len(rs)
        clear = [r["min_clearance_m"] for r in rs if r.get("min_clearance_m") is not None]
        ttg = [r["time_to_goal_s"] for r in rs if r["success"] and r.get("time_to_goal_s") is not None]
        cbf = [r["cbf_negative_fraction"] for r in rs if r.get("cbf_negative_fraction") is not None]
        p95 = [r["solve_ms_p95"] for r in rs if r.get("solve_ms_p95") is not None]

        def rate(cause: str, rs: list[dict[str, Any]] = rs) -> float:
            return sum(r.get("cause") == cause for r in rs) / len(rs)

        def median(field: str, rs: list[dict[str, Any]] = rs) -> float | None:
            xs = [r[field] for r in rs if r.get(field) is not None]
            return float(np.median(xs)) if xs else None

        out.append(
            {
                "world_type": w,
                "speed_m_s": v,
                "controller": c,
                "condition": cond,
                "flights": n,
                "success_rate": sum(r["success"] for r in rs) / n,
                "ground_contact_rate": rate("ground"),
                "obstacle_collision_rate": rate("obstacle"),
                "collision_rate": rate("ground") + rate("obstacle"),
                "false_abort_rate": rate("false_abort"),
                "abort_rate": rate("abort"),
                "timeout_rate": rate("timeout"),
                "achieved_speed_median_m_s": median("achieved_speed_m_s"),
                "risk_point_precision_median": median("risk_point_precision"),
                # Flights that constrained a moving point at some step (in a static world: a false motion).
                "moving_point_flights": sum(1 for r in rs if r.get("moving_point_steps", 0) > 0),
                "crashes": sum(1 for r in rs if "crash" in r),
                "clearance_median_m": float(np.median(clear)) if clear else None,
                "clearance_min_m": float(np.min(clear)) if clear else None,
                "time_to_goal_median_s": float(np.median(ttg)) if ttg else None,
                "cbf_negative_fraction": float(np.mean(cbf)) if cbf else None,
                "solve_ms_median": float(np.median([r["solve_ms_median"] for r in rs if r.get("solve_ms_median")]))
                if p95
                else None,
                "solve_ms_p95": float(np.median(p95)) if p95 else None,
                "solve_ms_max": float(max(r["solve_ms_max"] for r in rs if r.get("solve_ms_max"))) if p95 else None,
            }
        )
    return out


def _order(k: tuple[str, float, str, str]) -> tuple[int, int, float, int]:
    w, v, c, cond = k
    wi = WORLD_TYPES.index(w) if w in WORLD_TYPES else 99
    ci = CONTROLLERS.index(c) if c in CONTROLLERS else 99
    di = CONDITIONS.index(cond) if cond in CONDITIONS else 99
    return (di, wi, v, ci)


def print_table(cs: Sequence[dict[str, Any]]) -> str:
    def f(x: float | None, nd: int = 2) -> str:
        return "-" if x is None else f"{x:.{nd}f}"

    rows = [
        [
            c["condition"],
            c["world_type"],
            f"{c['speed_m_s']:g}",
            c["controller"],
            c["flights"],
            f"{100 * c['success_rate']:.0f}%",
            f"{100 * c['ground_contact_rate']:.0f}%",
            f"{100 * c['obstacle_collision_rate']:.0f}%",
            f"{100 * c['false_abort_rate']:.0f}%",
            f"{100 * (c['abort_rate'] + c['timeout_rate']):.0f}%",
            f(c["achieved_speed_median_m_s"], 1),
            f(c["risk_point_precision_median"]),
            f(c["clearance_median_m"]),
            f(c["clearance_min_m"]),
            f(c["time_to_goal_median_s"], 1),
            f(c["cbf_negative_fraction"], 3),
            f(c["solve_ms_p95"]),
        ]
        for c in cs
    ]
    text = table(
        rows,
        [
            "condition",
            "world",
            "m/s",
            "controller",
            "n",
            "success",
            "ground",
            "obstacle",
            "false abort",
            "abort/timeout",
            "v cruise",
            "precision",
            "clear med m",
            "clear min m",
            "t goal s",
            "h<0 frac",
            "solve p95 ms",
        ],
    )
    print(text)
    return text


def _save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


#: Each controller's marker and its small offset in speed, so that equal rates (common: 3 seeds
#: give 0, 1/3, 2/3, 1) do not hide each other.
_STYLE = {
    c: (m, (i - (len(CONTROLLERS) - 1) / 2) * 0.15) for i, (c, m) in enumerate(zip(CONTROLLERS, "osvD^", strict=True))
}


def _rate_line(ax: Any, pts: list[tuple[float, float]], ctrl: str, **kw: Any) -> None:
    """Success rate against speed of one controller (nothing when ``pts`` is empty)."""
    if pts:
        marker, dx = _STYLE.get(ctrl, ("o", 0.0))
        xs, ys = zip(*sorted(pts), strict=True)
        color = f"C{CONTROLLERS.index(ctrl)}" if ctrl in CONTROLLERS else None
        ax.plot([x + dx for x in xs], ys, marker=marker, color=color, **kw)


def _rate_axes(ax: Any, title: str) -> None:
    ax.set_title(title)
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("cruise speed, m/s")
    ax.grid(alpha=0.3)


def _plot_success(cs: Sequence[dict[str, Any]], out_png: Path) -> Path:
    """success_vs_speed.png: per world type and controller, nominal (solid) and realistic
    (dashed); the other conditions on their own panel, per world."""
    import matplotlib.pyplot as plt

    full = [c for c in cs if c["condition"] in FULL_CONDITIONS]
    worlds = [w for w in WORLD_TYPES if any(c["world_type"] == w for c in full)]
    conds = [c for c in cs if c["condition"] not in FULL_CONDITIONS]
    panels = len(worlds) + (1 if conds else 0)
    ncol = min(3, panels)
    nrow = math.ceil(panels / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.6 * ncol, 3.4 * nrow), squeeze=False)
    for ax, w in zip(axes.flat, worlds, strict=False):
        for ctrl in CONTROLLERS:
            for cond, ls in zip(FULL_CONDITIONS, ("-", "--"), strict=True):
                mine = [c for c in full if c["world_type"] == w and c["controller"] == ctrl and c["condition"] == cond]
                label = ctrl if cond == "nominal" else f"{ctrl} {cond}"
                _rate_line(ax, [(c["speed_m_s"], c["success_rate"]) for c in mine], ctrl, linestyle=ls, label=label)
        _rate_axes(ax, w)
        ax.set_ylabel("success rate")
    if conds:
        ax = axes.flat[len(worlds)]
        for ctrl, cond, w in sorted({(c["controller"], c["condition"], c["world_type"]) for c in conds}):
            mine = [c for c in conds if (c["controller"], c["condition"], c["world_type"]) == (ctrl, cond, w)]
            ls = "--" if cond == "wind_mass" else ":"
            pts = [(c["speed_m_s"], c["success_rate"]) for c in mine]
            _rate_line(ax, pts, ctrl, linestyle=ls, label=f"{ctrl} {cond} ({w})")
        _rate_axes(ax, "other conditions")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[panels:]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8)
    fig.suptitle("rnav bench flights: success (goal reached, no obstacle or ground contact)")
    return _save(fig, out_png)


def _plot_clearance(results: Sequence[dict[str, Any]], out_png: Path) -> Path:
    """clearance.png: min clearance per flight, per controller and speed (nominal, all worlds)."""
    import matplotlib.pyplot as plt

    speeds = sorted({r["speed_m_s"] for r in results})
    fig, axes = plt.subplots(1, len(speeds), figsize=(3.2 * len(speeds), 3.6), squeeze=False, sharey=True)
    for ax, v in zip(axes.flat, speeds, strict=True):
        data, labels = [], []
        for ctrl in CONTROLLERS:
            xs = [
                r["min_clearance_m"]
                for r in results
                if r["speed_m_s"] == v
                and r["controller"] == ctrl
                and r["condition"] == "nominal"
                and r.get("min_clearance_m") is not None
            ]
            if xs:
                data.append(xs)
                labels.append(ctrl.replace("_", "\n"))
        if data:
            ax.boxplot(data, tick_labels=labels)
        ax.axhline(0.0, color="r", lw=0.8)
        ax.set_title(f"{v:g} m/s")
        ax.tick_params(axis="x", labelsize=7)
    axes.flat[0].set_ylabel("min clearance per flight, m (< 0: contact)")
    fig.suptitle("clearance, nominal condition, all worlds")
    return _save(fig, out_png)


def plot(cs: Sequence[dict[str, Any]], results: Sequence[dict[str, Any]], out_dir: Path) -> list[Path]:
    """success_vs_speed.png and clearance.png (see :func:`_plot_success`, :func:`_plot_clearance`)."""
    import matplotlib

    matplotlib.use("Agg")
    return [_plot_success(cs, out_dir / "success_vs_speed.png"), _plot_clearance(results, out_dir / "clearance.png")]


def run(
    json_path: str | Path | None,
    out_dir: str | Path = "out/bench/flights",
    workers: int | None = None,
    quick: bool = False,
    seeds: int | Sequence[int] | None = None,
    only: dict[str, Sequence[Any]] | None = None,
    base_config: str = "sim",
    progress: bool = True,
    engine: str = "local",
    address: str | None = None,
) -> dict[str, Any]:
    """Fly the grid (or the quick subset) on ``engine`` (``local`` or ``ray``, joining the Ray
    cluster at ``address`` if given), print the table, write JSON, table and plots."""
    grid = QUICK if quick else Grid()
    if seeds is not None:
        seed_t = tuple(range(seeds)) if isinstance(seeds, int) else tuple(int(x) for x in seeds)
        grid = Grid(**{**asdict(grid), "seeds": seed_t})
    if only:
        grid = Grid(**{**asdict(grid), **{k: tuple(v) for k, v in only.items()}})
    for name, allowed in (
        ("world_types", WORLD_TYPES),
        ("controllers", CONTROLLERS),
        ("conditions", CONDITIONS),
    ):
        bad = [x for x in getattr(grid, name) if x not in allowed]
        if bad:
            raise ValueError(f"unknown {name}: {', '.join(map(str, bad))}; one of {', '.join(allowed)}")
    check_engine(engine, address)
    specs = grid.specs()
    out = Path(out_dir)
    workers = workers or os.cpu_count() or 1
    t0 = time.perf_counter()
    where = f"Ray at {address}" if address else ("a local Ray" if engine == "ray" else "local processes")
    print(f"rnav bench flights: {len(specs)} flights, {workers} workers ({where}), results in {out}/")
    results = fly_all(specs, out, workers, base_config, progress, engine, address)
    cs = cells(results)
    text = print_table(cs)
    (out / "table.txt").write_text(text + "\n")
    plots = plot(cs, results, out)
    data = {
        "machine": machine(),
        "rnav_version": __version__,
        "quick": quick,
        "grid": {k: list(v) for k, v in asdict(grid).items()},
        "definition": "success: goal (1 m) reached within 2 L / v + 20 s without touching an obstacle or the "
        "ground; failure causes (one per flight, first that applies): ground, obstacle, false_abort (aborted "
        "as unsafe where the truth shows a free way), abort, timeout; v cruise: median over flights of the "
        "mean speed while cruising (along-track v^2/a_max from either end); precision: median fraction of risk "
        "points within 0.3 m of an obstacle surface; clearance: ground-truth distance from the body sphere to "
        "the nearest surface; lock-step simulation, D435i artefacts on, simulated depth network",
        "flights": len(results),
        "wall_s": time.perf_counter() - t0,
        "cells": cs,
        "plots": [str(p) for p in plots],
    }
    write_json(json_path if json_path is not None else out / "flights.json", data)
    return data
