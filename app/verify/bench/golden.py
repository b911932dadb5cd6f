"""Golden flights: a fixed set of lock-step flights whose ``flight.csv`` must not change
under a refactoring (``rnav bench golden``).

Lock-step flights are deterministic: the same code, settings and seeds give the same rows.
This flies the default mission (``rnav sim``'s defaults), a fixed set of benchmark
flights (every controller, forests and poles, 3-10 m/s, a nominal and a disturbed
condition) and fault flights (brake, bridge, fallback, land, stop, a blocked goal),
hashes each ``flight.csv`` without the columns that measure wall time (``nmpc_ms``), and
either writes the manifest or compares against one. A refactoring that
must not change behaviour keeps every hash; one that fixes a named behaviour says which
flights change and why.

    rnav bench golden --out out/golden/before             # write the manifest
    rnav bench golden --out out/golden/after --check out/golden/before/golden.json
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
from pathlib import Path
from typing import Any

from app.records.summary import FlightSummary

#: Wall-clock measurements: they differ from run to run and say nothing of the behaviour.
WALL_COLUMNS = ("nmpc_ms",)

#: (world type, speed m/s, controller, condition, seed) of the benchmark flights.
BENCH_FLIGHTS: tuple[tuple[str, float, str, str, int], ...] = (
    ("forest_medium", 7.0, "rnav", "nominal", 0),
    ("forest_medium", 10.0, "rnav", "nominal", 1),
    ("forest_dense", 3.0, "rnav", "nominal", 2),
    ("forest_dense", 7.0, "rnav", "nominal", 3),
    ("poles", 10.0, "rnav", "nominal", 0),
    ("forest_medium", 7.0, "rnav", "wind_mass", 0),
    ("forest_medium", 5.0, "rnav", "realistic", 1),
    ("poles", 7.0, "cbf_qp", "realistic", 2),
    ("forest_medium", 5.0, "rnav_fixed_weights", "nominal", 0),
    ("forest_medium", 7.0, "cbf_qp", "nominal", 0),
    ("forest_dense", 7.0, "cbf_qp", "nominal", 3),
    ("forest_medium", 7.0, "tracking", "nominal", 0),
)


#: (fault name, seed) of the fault flights (``rnav bench faults``' scenario, lock-step only):
#: the supervisor's brake, bridge, fallback, land and stop paths, and a blocked goal.
FAULT_FLIGHTS: tuple[tuple[str, int], ...] = (
    ("camera_stall", 0),
    ("camera_stop", 0),
    ("nmpc_fail_long", 0),
    ("nmpc_slow", 0),
    ("state_stale", 0),
    ("goal_in_obstacle", 0),
)


def behaviour_digest(csv_text: str) -> str:
    """sha256 of a flight.csv without the wall-clock columns."""
    rows = list(csv.reader(io.StringIO(csv_text)))
    if not rows:
        return hashlib.sha256(b"").hexdigest()
    keep = [i for i, name in enumerate(rows[0]) if name not in WALL_COLUMNS]
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    for r in rows:
        w.writerow([r[i] for i in keep if i < len(r)])
    return hashlib.sha256(out.getvalue().encode()).hexdigest()


def _fly_default(folder: Path) -> FlightSummary:
    from app.mission import load_mission
    from app.settings import load_settings
    from app.simulate import fly_simulated, save
    from sitl.world import load_world

    res = fly_simulated(load_settings("sim"), load_mission("default"), load_world("forest"), seed=0)
    save(res, folder, report=False)
    return res.summary


def _fly_bench(key: tuple[str, float, str, str, int], folder: Path) -> FlightSummary:
    from app.simulate import fly_simulated, save
    from app.verify.bench.flights import FlightSpec, flight_inputs

    spec = FlightSpec(*key)
    settings, mission, world, _goal = flight_inputs(spec)
    res = fly_simulated(settings, mission, world, seed=spec.seed, stop_on_collision=True)
    save(res, folder, report=False)
    return res.summary


def _fly_fault(name: str, seed: int, folder: Path) -> FlightSummary:
    from app.simulate import save
    from app.verify.bench.faults import fault_scenario, fly_scenario

    scenario = fault_scenario(name, seed)
    assert scenario.fault is None or not scenario.fault.realtime, name
    res = fly_scenario(scenario, seed)
    save(res, folder, report=False)
    return res.summary


def run(out: Path, check: Path | None = None, only: int | None = None) -> int:
    """Fly the golden set into ``out``, write ``out/golden.json``; with ``check``, compare
    against that manifest and return 1 if any flight differs. ``only``: the first N flights."""
    from tqdm import tqdm

    out = Path(out)
    flights: list[tuple[str, Any]] = [("default", None)] + [("/".join(map(str, k)), k) for k in BENCH_FLIGHTS]
    flights += [(f"fault/{n}/{seed}", (n, seed)) for n, seed in FAULT_FLIGHTS]
    if only is not None:
        flights = flights[:only]
    manifest: dict[str, Any] = {}
    for name, key in tqdm(flights, desc="golden flights", unit="flight"):
        folder = out / name.replace("/", "_")
        if key is None:
            summary = _fly_default(folder)
        elif name.startswith("fault/"):
            summary = _fly_fault(*key, folder)
        else:
            summary = _fly_bench(key, folder)
        manifest[name] = {
            "digest": behaviour_digest((folder / "flight.csv").read_text()),
            "rows": sum(1 for _ in (folder / "flight.csv").open()) - 1,
            "mission_state": summary.mission_state,
            "reached_goal": bool(summary.reached_goal),
            "min_clearance_m": summary.min_clearance_m,
        }
    out.mkdir(parents=True, exist_ok=True)
    (out / "golden.json").write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"wrote {out / 'golden.json'}")
    if check is None:
        return 0
    ref = json.loads(Path(check).read_text())
    bad = 0
    for name, m in manifest.items():
        r = ref.get(name)
        same = r is not None and r["digest"] == m["digest"]
        bad += not same
        extra = (
            ""
            if same or r is None
            else f" (rows {r['rows']} -> {m['rows']}, {r['mission_state']} -> {m['mission_state']})"
        )
        print(f"{'same   ' if same else 'CHANGED'} {name}{extra}")
    print(f"{len(manifest) - bad}/{len(manifest)} flights unchanged")
    return 1 if bad else 0
