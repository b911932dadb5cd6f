"""``rnav bench sim``: how fast the lock-step simulation flies, world by world.

Flies ``rnav sim``'s flight (the ``sim`` settings, realistic, the default mission, seed 0) in every
shipped world (or ``worlds``) ``repeats`` times after one warm-up flight per process (numba
loads its kernels from the disk cache, CasADi's code is compiled: the "second run, caches
warm" of issue #18), and reports per world the simulated time, the wall time and its ratio to
the simulated time (``wall / sim``: below 1 the simulation runs faster than real time), and
the process's CPU time over the simulated time (``cpu / sim``, every thread: what a flight
costs a sweep whose workers fill every core). It checks determinism too: every repeat of a
world must give the same ``flight.csv`` (without its wall-time column); a difference is an
error, not a figure.

    rnav bench sim --json bench/results/sim_speed.json [--repeats 3] [--only forest,poles]
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from app.verify.bench.common import machine, table, write_json
from sitl.world import shipped_worlds

#: The worlds shipped in ``sitl/worlds`` (``rnav sim --world``).
SHIPPED_WORLDS: tuple[str, ...] = tuple(shipped_worlds())


class NotDeterministic(RuntimeError):
    """Two flights of the same world and seed wrote different ``flight.csv`` rows."""


def fly_once(world_name: str, speed_m_s: float | None = None, seed: int = 0) -> dict[str, Any]:
    """One ``rnav sim`` flight in ``world_name``: its figures and its behaviour digest."""
    from app.mission import load_mission
    from app.settings import load_settings
    from app.simulate import fly_simulated, save, with_realism
    from app.verify.bench.golden import behaviour_digest
    from sitl.world import load_world

    mission = load_mission("default")
    if speed_m_s is not None:
        mission = mission.with_speed(speed_m_s)
    settings, world = with_realism(load_settings("sim"), ideal=False), load_world(world_name)
    cpu0 = time.process_time()
    res = fly_simulated(settings, mission, world, seed=seed)
    cpu_s = time.process_time() - cpu0
    s = res.summary
    with tempfile.TemporaryDirectory() as tmp:
        save(res, Path(tmp), report=False)
        digest = behaviour_digest((Path(tmp) / "flight.csv").read_text())
    return {
        "sim_s": s.sim_time_s,
        "wall_s": s.wall_time_s,
        "wall_over_sim": s.wall_over_sim,
        "cpu_over_sim": cpu_s / s.sim_time_s,
        "reached_goal": s.reached_goal,
        "collided": s.collided,
        "frames_rendered": res.sim.frames_rendered,
        "digest": digest,
    }


def run(
    json_path: str | None,
    worlds: tuple[str, ...] | None = None,
    repeats: int = 3,
    speed_m_s: float | None = None,
) -> dict[str, Any]:
    """Fly every world of ``worlds`` (default: all shipped) ``repeats`` times; print the table,
    write ``json_path``. Raises :class:`NotDeterministic` if a world's repeats differ."""
    from tqdm import tqdm

    names = worlds or SHIPPED_WORLDS
    unknown = [w for w in names if w not in SHIPPED_WORLDS]
    if unknown:
        raise SystemExit(
            f"rnav bench sim: --only {','.join(unknown)}: not a shipped world ({', '.join(SHIPPED_WORLDS)})"
        )
    fly_once(names[0], speed_m_s)  # warm-up: caches loaded, code compiled
    out: dict[str, Any] = {"machine": machine(), "repeats": repeats, "speed_m_s": speed_m_s, "worlds": {}}
    rows = []
    bar = tqdm(total=len(names) * repeats, desc="lock-step flights", unit="flight")
    for name in names:
        runs = []
        for _ in range(repeats):
            runs.append(fly_once(name, speed_m_s))
            bar.update()
        digests = {r["digest"] for r in runs}
        if len(digests) != 1:
            bar.close()
            raise NotDeterministic(f"{name}: {len(digests)} different flight.csv in {repeats} flights of seed 0")
        ratio = [r["wall_over_sim"] for r in runs]
        cpu = [r["cpu_over_sim"] for r in runs]
        res = {
            "sim_s": runs[0]["sim_s"],
            "wall_over_sim_median": statistics.median(ratio),
            "wall_over_sim_min": min(ratio),
            "wall_over_sim_max": max(ratio),
            "cpu_over_sim_median": statistics.median(cpu),
            "reached_goal": runs[0]["reached_goal"],
            "collided": runs[0]["collided"],
            "frames_rendered": runs[0]["frames_rendered"],
            "digest": runs[0]["digest"],
        }
        out["worlds"][name] = res
        rows.append(
            [
                name,
                res["sim_s"],
                res["wall_over_sim_median"],
                res["wall_over_sim_min"],
                res["wall_over_sim_max"],
                res["cpu_over_sim_median"],
                "goal" if res["reached_goal"] else "no goal",
            ]
        )
    bar.close()
    print(table(rows, ["world", "sim s", "wall/sim median", "min", "max", "cpu/sim", "outcome"]))
    write_json(json_path, out)
    return out
