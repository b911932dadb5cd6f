"""``rnav bench faults``: every fault of :mod:`app.verify.faults` over several seeds, and bad inputs.

Each fault is injected 2 s into a flight through a medium-density forest at 3 m/s (the
benchmark's ``forest_medium`` worlds) and, for the faults of the control path and the
reference, through the benchmark's moving-obstacle worlds (:data:`WORLDS`: people crossing,
a sphere flying at the vehicle; ``--only worlds=...`` picks some), flown in lock-step (in real time for a fault marked
``realtime``; none is now). Per fault: flights, collisions, crashes (rnav raised), whether
the defined safe response happened and how fast (injection to the first marker of it), and
whether the mission ended as defined (recovered, or stopped safely). ``none`` is the same
flights without a fault: the reference. The process faults (:data:`PROCESS_FAULTS`: SIGKILL,
SIGKILL with the autopilot's failsafe timeout left at PX4's default, SIGTERM) are flown
against ``rnav mock-px4`` in real time. A crash into the ground counts as a collision. Bad
inputs: generated invalid missions and settings (:mod:`app.verify.badinput`) through the real
loaders, and malformed MAVLink into the mock autopilot.
Resumable: flights already in ``faults.jsonl`` are not flown again.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from app.verify.bench.common import machine, table, write_json

SPEED_M_S = 3.0
WORLD = "forest_medium"
#: The worlds of the control-path faults and of the reference (``none``): the forest, and the
#: moving obstacles (a fault while something walks into the path). The mission and process
#: faults fly the forest only (a goal in a trunk needs a trunk; ``rnav mock-px4`` does not
#: move obstacles).
WORLDS = (WORLD, "dynamic_crossing", "dynamic_oncoming")


#: Missions that become unsafe, flown in the same worlds, with their defined response.
MISSION_FAULTS = {
    "goal_in_obstacle": "the goal is inside a trunk: seen blocked (or no progress): brake, hold, land",
}


def goal_in_a_trunk(world: Any, goal: np.ndarray) -> np.ndarray:
    """The centre (NED, m) of the trunk nearest the middle of the path to ``goal``, at its altitude."""
    c = world.cylinders
    L = float(goal[0])
    mid = (c[:, 0] > 0.3 * L) & (c[:, 0] < 0.7 * L)
    i = int(np.argmin(np.where(mid, np.abs(c[:, 0] - 0.5 * L) + 2.0 * np.abs(c[:, 1]), np.inf)))
    return np.array([c[i, 0], c[i, 1], goal[2]])


class Scenario(NamedTuple):
    """One flight of the fault bench: its settings, mission, world and fault (None: no fault)."""

    settings: Any
    mission: Any
    world: Any
    fault: Any


def fault_scenario(name: str, seed: int, world: str = WORLD) -> Scenario:
    """The :class:`Scenario` of one flight with fault ``name`` (a control-path fault, a mission
    fault, or ``none``) in the bench's world type ``world`` (one of :data:`WORLDS`) and seed."""
    from app.verify.bench.flights import FlightSpec, flight_inputs, mission_for
    from app.verify.faults import FAULTS

    if world not in WORLDS or (world != WORLD and name in MISSION_FAULTS):
        raise ValueError(f"fault {name!r} is not flown in world {world!r} (the worlds: {', '.join(WORLDS)})")
    spec = FlightSpec(world, SPEED_M_S, "rnav", "nominal", seed)
    settings, mission, world, goal = flight_inputs(spec)
    if name in MISSION_FAULTS:  # unreachable without contact: within 0.3 m of a trunk's axis
        mission = mission_for(spec, goal_in_a_trunk(world, goal)).model_copy(update={"goal_radius_m": 0.3})
    return Scenario(settings, mission, world, FAULTS.get(name))


def fly_scenario(scenario: Scenario, seed: int) -> Any:
    """The :class:`~app.simulate.SimResult` of a :func:`fault_scenario`: its fault injected,
    ended at the first contact, in real time if the fault is a real-time one."""
    from app.simulate import fly_simulated
    from app.verify.faults import injector

    settings, mission, world, fault = scenario
    return fly_simulated(
        settings,
        mission,
        world,
        seed=seed,
        faults=injector(fault) if fault is not None else None,
        stop_on_collision=True,
        realtime=fault.realtime if fault is not None else False,
    )


def fly_with_fault(name: str, seed: int, world: str = WORLD) -> dict[str, Any]:
    """One flight with fault ``name`` (a control-path fault, a mission fault, or ``none``) in
    world type ``world``."""
    from app.verify.faults import reaction_s

    scenario = fault_scenario(name, seed, world)
    fault = scenario.fault
    t0 = time.perf_counter()
    try:
        res = fly_scenario(scenario, seed)
    except Exception as e:  # rnav itself failed: the worst outcome, counted
        return {
            "fault": name,
            "world": world,
            "seed": seed,
            "crashed": True,
            "error": f"{type(e).__name__}: {e}",
            "collided": False,
        }
    s = res.summary
    react = reaction_s(fault, res.recorder.events, res.sim.autopilot.events) if fault is not None else math.nan
    state = s.mission_state
    as_defined = (state in fault.outcomes) if fault is not None else state == "done"
    responded = (math.isfinite(react) if fault.safe else None) if fault is not None else None
    if name in MISSION_FAULTS:  # found blocked (or no progress), then braked and landed
        responded = bool({"goal_blocked", "no_progress"} & set(s.faults))
        as_defined = state == "aborted" and responded and not res.sim.autopilot.armed
    return {
        "fault": name,
        "world": world,
        "seed": seed,
        "crashed": False,
        "collided": bool(s.collided),
        "min_clearance_m": s.min_clearance_m,
        "ground_impact_m_s": s.ground_impact_m_s,
        "mission_state": state,
        "reached_goal": bool(s.reached_goal),
        "outcome_as_defined": as_defined,
        "safe_response": responded,
        "reaction_ms": react * 1e3 if math.isfinite(react) else None,
        "faults_recorded": s.faults,
        "final_mode": res.sim.autopilot.mode.value,
        "armed_at_end": bool(res.sim.autopilot.armed),
        "wall_s": time.perf_counter() - t0,
    }


# --------------------------------------------------------------------------- process faults
#: The faults on rnav's process, flown against ``rnav mock-px4``, with their defined response.
#: ``sigkill_px4_default`` is the comparison: rnav told not to touch the autopilot
#: (``autopilot.params: ignore``), which then keeps PX4's default COM_OF_LOSS_T of 1 s.
PROCESS_FAULTS = {
    "sigkill": "the autopilot's offboard-loss failsafe (COM_OF_LOSS_T set to 0.3 s by rnav): RTL, which lands",
    "sigkill_px4_default": "the same with PX4's default COM_OF_LOSS_T of 1 s (comparison, not rnav's setting)",
    "sigterm": "rnav commands the autopilot's landing, waits for the disarm, exits",
}


def _inputs(tmp: Path, seed: int) -> tuple[Path, Path]:
    """The benchmark's world and mission of ``seed`` as files in ``tmp`` (world, mission)."""
    import yaml

    from app.verify.bench.flights import FlightSpec, mission_for, scenario_file

    wf, goal = scenario_file(WORLD, seed)
    mission = mission_for(FlightSpec(WORLD, SPEED_M_S, "rnav", "nominal", seed), goal)
    world_path, mission_path = tmp / "world.yaml", tmp / "mission.yaml"
    world_path.write_text(yaml.safe_dump(wf.model_dump(mode="json"), sort_keys=False))
    mission_path.write_text(yaml.safe_dump(mission.model_dump(mode="json", exclude_none=True), sort_keys=False))
    return world_path, mission_path


def _rnav_fly(tmp: Path, world: Path, mission: Path, port: int, params: str) -> subprocess.Popen[bytes]:
    """``rnav fly`` in its own process against the mock autopilot on ``port``."""
    cfg = tmp / "cfg.yaml"
    cfg.write_text(
        "drivers: {flight_controller: mavsdk, camera: mock, "
        f"mavsdk: {{address: 'udpin://127.0.0.1:{port}'}}}}\n"
        "perception: {depth_net: {backend: simulated}}\n"
        f"autopilot: {{params: {params}}}\n"
    )
    return subprocess.Popen(
        [
            *(sys.executable, "-m", "app", "fly", "--mission", str(mission), "--config", str(cfg)),
            *("--camera", "mock", "--world", str(world), "--out", str(tmp / "f")),
            *("-q", "--no-report"),
        ],
        stdout=subprocess.DEVNULL,
        stderr=(tmp / "fly.err").open("w"),  # a file: a pipe nobody reads would block rnav
    )


def _signal_in_offboard(proc: subprocess.Popen[bytes], truth_path: Path, sig: str) -> tuple[int, float] | None:
    """Signal ``proc`` 2 s after the autopilot entered offboard; (exit code, the signal's Unix
    time), or None when rnav ended before offboard."""
    from app.fly import read_truth

    t_end = time.monotonic() + 90
    while time.monotonic() < t_end and proc.poll() is None:
        time.sleep(0.1)
        if truth_path.exists() and any(m == "offboard" for _t, m in read_truth(truth_path)["modes"]):
            break
    if proc.poll() is not None:
        return None
    time.sleep(2.0)
    t_sig_unix = time.time()
    proc.send_signal(signal.SIGKILL if sig == "sigkill" else signal.SIGTERM)
    try:
        rc = proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        rc = -999
    return rc, t_sig_unix


def fly_process_fault(name: str, seed: int) -> dict[str, Any]:
    """``rnav fly`` against ``rnav mock-px4`` (real time); SIGKILL or SIGTERM 2 s into offboard."""
    from app.fly import mock_px4_process, read_truth

    sig = "sigterm" if name == "sigterm" else "sigkill"
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="rnav-fault-") as tmp_s:
        tmp = Path(tmp_s)
        world_path, mission_path = _inputs(tmp, seed)
        with mock_px4_process(tmp, world=str(world_path), seed=seed) as (port, truth_path):
            params = "ignore" if name == "sigkill_px4_default" else "set"
            proc = _rnav_fly(tmp, world_path, mission_path, port, params)
            ended = _signal_in_offboard(proc, truth_path, sig)
            if ended is None:
                err = (tmp / "fly.err").read_text()[-300:]
                return {
                    "fault": name,
                    "world": WORLD,
                    "seed": seed,
                    "crashed": True,
                    "error": f"rnav fly ended before offboard: {err}",
                }
            rc, t_sig_unix = ended
            time.sleep(7.0)  # the autopilot's failsafe (COM_OF_LOSS_T), its hold and landing
            truth = read_truth(truth_path)
    # The mock's clock starts at its started_unix_s: the signal's time on that clock.
    t_sig = t_sig_unix - truth["started_unix_s"]
    modes: list[str] = []
    for _t, m in truth["modes"]:
        if not modes or modes[-1] != m:
            modes.append(m)
    after = modes[modes.index("offboard") + 1 :] if "offboard" in modes else []
    leave = [t for t, m in truth["modes"] if t >= t_sig and m != "offboard"]
    react = (leave[0] - t_sig) if leave else math.inf
    # What PX4 does (and the mock, row by row): without RC its offboard-loss failsafe is RTL,
    # which lands; after SIGTERM rnav commands the landing. (The mode after the disarm is the
    # autopilot's own.)
    expected = ["return", "land"] if sig == "sigkill" else ["land"]
    return {
        "fault": name,
        "world": WORLD,
        "seed": seed,
        "crashed": sig == "sigterm" and rc != 0 and rc != 3,
        "collided": bool(truth.get("collided")),
        "min_clearance_m": truth.get("min_clearance_m"),
        "ground_impact_m_s": truth.get("ground_impact_m_s"),
        "modes_after_offboard": after,
        "exit_code": rc,
        "safe_response": bool(leave),
        "outcome_as_defined": after[: len(expected)] == expected,
        "reaction_ms": react * 1e3 if math.isfinite(react) else None,
        "wall_s": time.perf_counter() - t0,
    }


# --------------------------------------------------------------------------- bad inputs
def bad_inputs(seed: int = 0, n_random: int = 150, n_mavlink: int = 600) -> dict[str, Any]:
    """Generated invalid documents through the real loaders; malformed MAVLink into the mock."""
    from app.fly import free_udp_port
    from app.settings import load_settings
    from app.verify.badinput import check_document, documents, mavlink_datagrams
    from sitl.mock_px4 import MockPx4
    from sitl.world import load_world

    rng = np.random.default_rng(seed)
    tried = rejected = crashed = accepted = 0
    findings: list[str] = []
    per_cat: dict[str, int] = {}
    for kind in ("mission", "settings"):
        for bad in documents(kind, rng, n_random):
            tried += 1
            per_cat[f"{kind}/{bad.category}"] = per_cat.get(f"{kind}/{bad.category}", 0) + 1
            verdict = check_document(bad)
            if verdict == "rejected":
                rejected += 1
            elif verdict == "accepted":
                accepted += 1
                findings.append(f"{kind}/{bad.category}: accepted {bad.data[:80]!r}")
            else:
                crashed += 1
                findings.append(f"{kind}/{bad.category}: {verdict}")
    px4 = MockPx4(
        load_settings("sim").sim_spec(), load_world("empty"), 0, target=f"127.0.0.1:{free_udp_port()}", listen_port=0
    )
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav_tried = mav_crashed = 0
    try:
        for cat, data in mavlink_datagrams(rng, n_mavlink):
            mav_tried += 1
            per_cat[f"mavlink/{cat}"] = per_cat.get(f"mavlink/{cat}", 0) + 1
            sock.sendto(data, ("127.0.0.1", px4.listen_port))
            try:
                px4.step()
            except Exception as e:  # the mock must never die of its input
                mav_crashed += 1
                findings.append(f"mavlink/{cat}: {type(e).__name__}: {e}")
        alive = bool(np.all(np.isfinite(px4.sim.plant.x)))
    finally:
        sock.close()
        px4.conn.close()
    return {
        "tried": tried + mav_tried,
        "rejected": rejected + (mav_tried - mav_crashed),
        "crashed": crashed + mav_crashed,
        "accepted_invalid": accepted,
        "documents": {"tried": tried, "rejected": rejected, "crashed": crashed, "accepted": accepted},
        "mavlink": {
            "tried": mav_tried,
            "ignored": mav_tried - mav_crashed,
            "crashed": mav_crashed,
            "malformed_counted": px4.truth.malformed,
            "state_finite_after": alive,
        },
        "categories": per_cat,
        "findings": findings[:50],
    }


# --------------------------------------------------------------------------- the run
def _summarise(rows: list[dict[str, Any]], reference: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """Per fault. ``collisions_caused``: collided where the same seed without the fault did not
    (the reference flight already collides on some seeds: those are not the fault's)."""
    react = [r["reaction_ms"] for r in rows if r.get("reaction_ms") is not None]
    return {
        "flights": len(rows),
        "collisions": sum(bool(r.get("collided")) for r in rows),
        "collisions_caused": sum(
            bool(r.get("collided")) and not bool(reference.get(r["seed"], {}).get("collided")) for r in rows
        ),
        "crashes": sum(bool(r.get("crashed")) for r in rows),
        "safe_response": sum(bool(r.get("safe_response")) for r in rows),
        "outcome_as_defined": sum(bool(r.get("outcome_as_defined")) for r in rows),
        "reaction_ms_median": float(np.median(react)) if react else None,
        "reaction_ms_max": float(np.max(react)) if react else None,
    }


#: The faults of ``--quick`` (CI's smoke test of the command; ``make test`` flies every fault):
#: the reference, and one of the camera, the controller, the autopilot link and the mission.
QUICK = (
    "none",
    "camera_stall",
    "nmpc_fail_long",
    "state_stale",
    "goal_in_obstacle",
)


Job = tuple[str, int, str]  # (fault, seed, world type)


def _jobs(
    quick: bool,
    seeds: int | Sequence[int] | None,
    only: list[str] | None,
    processes: bool,
    worlds: Sequence[str] | None = None,
) -> tuple[list[Job], list[int]]:
    """The (fault, seed, world) flights to fly, the in-process ones first; and the seeds.
    ``worlds``: the world types (default :data:`WORLDS`; ``quick``: the forest only); the
    mission and process faults fly in the forest only, when it is among them."""
    from app.verify.faults import FAULTS

    names = list(QUICK) if quick else ["none", *FAULTS, *MISSION_FAULTS]
    if only:
        names = [n for n in names if n in only]
    seed_list = list(range(seeds or (1 if quick else 3))) if seeds is None or isinstance(seeds, int) else list(seeds)
    world_list = list(worlds) if worlds else ([WORLD] if quick else list(WORLDS))
    bad = [w for w in world_list if w not in WORLDS]
    if bad:
        raise ValueError(f"rnav bench faults: unknown world {bad[0]!r}; the worlds: {', '.join(WORLDS)}")
    procs = [n for n in PROCESS_FAULTS if (n in only if only else not quick and processes)]
    jobs = [(n, s, w) for w in world_list for n in names for s in seed_list if w == WORLD or n not in MISSION_FAULTS]
    if WORLD in world_list:
        jobs += [(n, s, WORLD) for n in procs for s in seed_list]
    return jobs, seed_list


def _lockstep(name: str) -> bool:
    """Whether the fault's flight is lock-step (deterministic whatever the load: it may share the machine)."""
    from app.verify.faults import FAULTS

    return name not in PROCESS_FAULTS and not (name in FAULTS and FAULTS[name].realtime)


def _fly_all(
    jobs: list[Job],
    log_path: Path,
    workers: int = 1,
    engine: str = "local",
    address: str | None = None,
) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """Fly ``jobs``, appending each result to ``log_path``; the rows per (fault, world).
    Resumable: flights already in the log (same fault, seed, world) are not flown again. The
    lock-step flights go on ``engine``'s workers (:mod:`app.verify.bench.engine`: ``workers``
    local processes, one core each, or Ray); the real-time ones and the process faults after
    them, alone, here."""
    from tqdm import tqdm

    from app.verify.bench.engine import map_unordered

    done: dict[Job, dict[str, Any]] = {}
    if log_path.exists():
        for line in log_path.read_text().splitlines():
            with contextlib.suppress(json.JSONDecodeError, KeyError):
                r = json.loads(line)
                done[(r["fault"], int(r["seed"]), r.get("world", WORLD))] = r
    todo = [j for j in jobs if j not in done]
    pooled = [j for j in todo if _lockstep(j[0])] if workers > 1 or engine != "local" else []
    alone = [j for j in todo if j not in pooled]
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), unit="flight", dynamic_ncols=True)

    def keep(f: Any, job: Job, r: dict[str, Any]) -> None:
        f.write(json.dumps(r, default=str) + "\n")
        f.flush()
        done[job] = r
        bar.update(1)

    with log_path.open("a") as f:
        for i, r in map_unordered(fly_with_fault, pooled, workers, engine, address):
            keep(f, pooled[i], r)
        for name, seed, world in alone:
            r = fly_process_fault(name, seed) if name in PROCESS_FAULTS else fly_with_fault(name, seed, world)
            keep(f, (name, seed, world), r)
    bar.close()
    rows: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for job in jobs:
        rows.setdefault((job[0], job[2]), []).append(done[job])
    return rows


def _table(faults: dict[str, dict[str, Any]], world: str = WORLD) -> str:
    """One line per fault (of world type ``world``): its defined response, collisions, crashes,
    responses, reaction times."""
    from app.verify.faults import FAULTS

    def response(name: str) -> str:
        return (
            FAULTS[name].response
            if name in FAULTS
            else (PROCESS_FAULTS | MISSION_FAULTS).get(name, "reference: no fault")
        )

    def responds(name: str) -> bool:
        return name != "none" and (name not in FAULTS or FAULTS[name].safe)

    def ms(x: float | None) -> str:
        return "-" if x is None else f"{x:.0f}"

    rows = [
        [
            name,
            response(name)[:60],
            d["flights"],
            d["collisions"],
            d["collisions_caused"] if name != "none" else "-",
            d["crashes"],
            f"{d['safe_response']}/{d['flights']}"
            if name != "none" and (name not in FAULTS or FAULTS[name].safe)
            else "-",
            f"{d['outcome_as_defined']}/{d['flights']}",
            ms(d["reaction_ms_median"]),
            ms(d["reaction_ms_max"]),
        ]
        for name, d in faults.items()
    ]
    head = ["fault", "defined response", "flights", "collisions", "caused", "crashes", "responded", "as defined"]
    return f"{world}:\n" + table(rows, [*head, "react med ms", "react max ms"])


def run(
    json_path: str | Path | None,
    quick: bool = False,
    seeds: int | Sequence[int] | None = None,
    out_dir: str | Path = "out/bench/faults",
    processes: bool = True,
    only: list[str] | None = None,
    workers: int | None = None,
    engine: str = "local",
    address: str | None = None,
    worlds: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Fly every fault (``quick``: :data:`QUICK`) on ``seeds`` in ``worlds`` (default
    :data:`WORLDS`; quick: the forest), and the bad-input campaign; prints the tables (one per
    world), writes ``table.txt``, ``faults.jsonl`` (one line per flight) and the JSON (the
    forest's faults under ``faults``, every world's under ``worlds``); ``workers``: processes
    for the lock-step flights (default: the cores), on ``engine`` (``local`` or ``ray``,
    joining ``address`` if given)."""
    from app.verify.bench.engine import check_engine

    check_engine(engine, address)
    jobs, seed_list = _jobs(quick, seeds, only, processes, worlds)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = _fly_all(jobs, out / "faults.jsonl", workers or len(os.sched_getaffinity(0)), engine, address)
    per_world: dict[str, dict[str, Any]] = {}
    for (name, world), rs in rows.items():
        reference = {int(r["seed"]): r for r in rows.get(("none", world), [])}
        per_world.setdefault(world, {})[name] = _summarise(rs, reference)
    faults = per_world.get(WORLD, {})
    bad = bad_inputs(0, 40 if quick else 150, 200 if quick else 600)
    text = "\n\n".join(_table(fs, world) for world, fs in per_world.items())
    print(text)
    print(
        f"bad inputs: {bad['tried']} tried, {bad['rejected']} rejected or ignored, {bad['crashed']} crashed, "
        f"{bad['accepted_invalid']} invalid documents accepted"
    )
    (out / "table.txt").write_text(text + "\n")
    data = {
        "machine": machine(),
        "world": WORLD,
        "speed_m_s": SPEED_M_S,
        "seeds": len(seed_list),
        "faults": faults,
        "worlds": per_world,
        "bad_inputs": {k: bad[k] for k in ("tried", "rejected", "crashed")}
        | {k: bad[k] for k in ("accepted_invalid", "documents", "mavlink", "categories", "findings")},
        "flights": [r for rs in rows.values() for r in rs],
        "pid": os.getpid(),
    }
    write_json(json_path if json_path is not None else out / "faults.json", data)
    return data
