"""rnav bench flights: scenarios, settings per controller and condition, determinism, resume, cells."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.settings import load_settings
from app.verify.bench import flights as B


def test_scenarios_are_fixed_by_the_seed() -> None:
    for wt in B.WORLD_TYPES:
        w1, g1 = B.scenario(wt, 3)
        w2, g2 = B.scenario(wt, 3)
        np.testing.assert_array_equal(w1.cylinders, w2.cylinders)
        np.testing.assert_array_equal(g1, g2)
        assert 30.0 <= g1[0] <= 40.0 and g1[2] == -B.ALTITUDE_M
        # Take-off and goal are clear of obstacles.
        assert w1.distance(np.array([0.0, 0.0, -1.5])) > 1.0
        assert w1.distance(g1) > 1.0
    a, _ = B.scenario("forest_medium", 0)
    b, _ = B.scenario("forest_medium", 1)
    assert not np.array_equal(a.cylinders, b.cylinders)
    n = [
        len(B.scenario(w, 0)[0].cylinders) / B.goal_distance_m(w, 0)
        for w in ("forest_sparse", "forest_medium", "forest_dense")
    ]
    assert n[0] < n[1] < n[2]


def test_the_wall_stands_across_the_line() -> None:
    """The ``wall`` world type: one 2-8 m wide, 6 m tall wall, seeded, which the straight line
    from the take-off to the goal at the mission's altitude runs into."""
    for seed in range(20):
        w, goal = B.scenario("wall", seed)
        ((_n, _e, _d, _sx, sy, sz, *_q),) = w.boxes
        assert 1.0 <= sy <= 4.0 and sz == 3.0  # half sizes
        line = np.linspace([0.0, 0.0, -B.ALTITUDE_M], goal, 400)
        assert min(w.distance(p) for p in line) < 0.0, seed


def test_moving_obstacles_are_timed_to_meet_the_vehicle() -> None:
    """dynamic_crossing: each person reaches the line within 1 s of when a vehicle at cruise
    passes there; dynamic_oncoming: the sphere, flying at it along the line, is where the
    vehicle would be, mid-course. Seeded: where, when, how fast."""
    for seed in range(5):
        for v in (3.0, 5.0):
            w, goal = B.scenario("dynamic_crossing", seed, v)
            assert len(w.motions) >= 2 and len(w.cylinders) == len(w.motions)
            for _kind, i, m in w.motions:
                n, e0 = w.cylinders[i, 0], w.cylinders[i, 1]
                ve = m.velocity_m_s[1]
                assert 1.0 <= abs(ve) <= 1.5 and e0 * ve < 0  # walking towards the line
                t_line = m.start_s + abs(e0 / ve)
                assert abs(t_line - (B.FLYING_AT_S + n / v)) <= 1.0 + 1e-9
            w, goal = B.scenario("dynamic_oncoming", seed, v)
            ((_kind, i, m),) = w.motions
            assert 2.0 <= -m.velocity_m_s[0] <= 3.0
            hit = [
                t
                for t in np.arange(0.0, 2 * goal[0] / v, 0.05)
                if np.linalg.norm(w.at(t).spheres[i, :2] - [min(max(0.0, (t - B.FLYING_AT_S) * v), goal[0]), 0.0]) < 1.0
            ]
            assert hit, (seed, v)  # it is at the vehicle's place at some moment of the course
    a, _ = B.scenario("dynamic_crossing", 1)
    b, _ = B.scenario("dynamic_crossing", 1)
    assert np.array_equal(a.cylinders, b.cylinders) and a.motions == b.motions


def test_settings_per_controller_and_condition() -> None:
    base = load_settings("sim")
    s = B.settings_for(B.FlightSpec("poles", 3.0, "rnav_fixed_weights", "no_net", 0), base)
    assert s.nmpc.adaptive_weights is False and s.perception.depth_net.backend == "none"
    s = B.settings_for(B.FlightSpec("poles", 3.0, "cbf_qp", "wind_mass", 1), base)
    assert s.runtime.controller == "cbf_qp" and s.sim.wind_gust_std_m_s > 0
    assert s.sim.plant_mass_scale == pytest.approx(1 / 0.9)
    s = B.settings_for(B.FlightSpec("poles", 3.0, "rnav", "nominal", 0), base)
    assert s == base
    with pytest.raises(ValueError, match="unknown controller"):
        B.settings_for(B.FlightSpec("poles", 3.0, "magic", "nominal", 0), base)
    specs = B.Grid().specs()
    assert len({s.key for s in specs}) == len(specs)
    assert {s.condition for s in specs} == set(B.CONDITIONS)
    assert all(s.world_type == "forest_medium" for s in specs if s.condition not in B.FULL_CONDITIONS)
    full = {(s.world_type, s.controller) for s in specs if s.condition == "realistic"}
    assert full == {(s.world_type, s.controller) for s in specs if s.condition == "nominal"}
    s = B.settings_for(B.FlightSpec("poles", 3.0, "rnav", "realistic_no_hte", 0), base)
    assert s.sim.realism == "realistic" and not s.vehicle.hover_estimate.enabled
    assert s.vehicle.disturbance_estimate.enabled and s.vehicle.setpoint_latency_s > 0
    s = B.settings_for(B.FlightSpec("poles", 3.0, "rnav", "realistic_no_dist", 0), base)
    assert s.vehicle.hover_estimate.enabled and not s.vehicle.disturbance_estimate.enabled
    s = B.settings_for(B.FlightSpec("poles", 3.0, "rnav", "realistic_no_latency", 0), base)
    assert s.vehicle.setpoint_latency_s == 0 and s.vehicle.estimate_delay_s == 0
    assert s.vehicle.disturbance_estimate.enabled
    s = B.settings_for(B.FlightSpec("poles", 3.0, "rnav", "realistic_no_comp", 0), base)
    v = s.vehicle
    assert not (v.hover_estimate.enabled or v.disturbance_estimate.enabled or v.setpoint_latency_s)


SPECS = [
    B.FlightSpec("forest_sparse", 5.0, "rnav", "nominal", 0),
    B.FlightSpec("poles", 5.0, "tracking", "nominal", 0),
]


@pytest.mark.slow
def test_flights_are_deterministic_across_worker_counts_engines_and_resume(tmp_path: Path, monkeypatch) -> None:
    """One worker, two local processes, and a local Ray cluster started here (--engine ray):
    the same flights, the same cells; resumed, nothing is flown again (either engine)."""
    one = B.fly_all(SPECS, tmp_path / "w1", workers=1, progress=False)
    two = B.fly_all(SPECS, tmp_path / "w2", workers=2, progress=False)
    on_ray = B.fly_all(SPECS, tmp_path / "ray", workers=2, progress=False, engine="ray")
    for a, b, c in zip(one, two, on_ray, strict=True):
        assert "crash" not in a, a
        assert "crash" not in c, c
        for k in ("success", "collided", "timeout", "min_clearance_m", "time_to_goal_s", "sim_time_s"):
            assert a[k] == b[k] == c[k], (a["key"], k)

    def flown(cs: list[dict]) -> list[dict]:  # the solve times are wall clock: per machine and load
        return [{k: v for k, v in c.items() if not k.startswith("solve_ms")} for c in cs]

    assert flown(B.cells(on_ray)) == flown(B.cells(one))
    by = {r["controller"]: r for r in one}
    assert by["rnav"]["success"] and by["rnav"]["min_clearance_m"] > 0
    assert by["tracking"]["collided"]  # no avoidance: the floor of the benchmark
    # Resume: nothing is flown again.
    monkeypatch.setattr(B, "_run_one", lambda *a: pytest.fail("flew a finished flight again"))
    again = B.fly_all(SPECS, tmp_path / "w1", workers=1, progress=False)
    assert [r["key"] for r in again] == [s.key for s in SPECS]
    again = B.fly_all(SPECS, tmp_path / "ray", workers=2, progress=False, engine="ray")
    assert [r["key"] for r in again] == [s.key for s in SPECS]
    assert len((tmp_path / "w1" / "flights.jsonl").read_text().splitlines()) == 2
    cs = B.cells(one)
    keys = {
        "world_type",
        "speed_m_s",
        "controller",
        "condition",
        "flights",
        "success_rate",
        "collision_rate",
        "timeout_rate",
        "clearance_median_m",
        "clearance_min_m",
        "time_to_goal_median_s",
        "cbf_negative_fraction",
        "solve_ms_p95",
    }
    assert all(keys <= set(c) for c in cs) and len(cs) == 2
    assert json.dumps(cs)  # JSON-ready
    paths = B.plot(cs, one, tmp_path)
    assert all(p.stat().st_size > 1000 for p in paths)


def test_a_cut_line_is_flown_again(tmp_path: Path) -> None:
    p = tmp_path / "flights.jsonl"
    p.write_text(json.dumps({"key": "a", "success": True}) + "\n" + '{"key": "b", "succ')
    assert set(B.load_done(p)) == {"a"}


def test_a_worker_ends_with_its_killed_parent(tmp_path: Path) -> None:
    """A parent killed by SIGKILL (the pool's shutdown never runs): its child, watching with
    exit_with_parent, ends instead of flying on as an orphan."""
    import os
    import signal
    import subprocess
    import sys
    import time

    pid_file = tmp_path / "child.pid"
    child = (
        "import os, time, pathlib; from drivers.clock import exit_with_parent; "
        f"exit_with_parent(0.05); pathlib.Path({str(pid_file)!r}).write_text(str(os.getpid())); time.sleep(120)"
    )
    parent = subprocess.Popen(
        [
            sys.executable,
            "-c",
            f"import subprocess, sys, time; subprocess.Popen([sys.executable, '-c', {child!r}]); time.sleep(120)",
        ]
    )
    try:
        for _ in range(600):  # the child is up (importing rnav takes a few seconds on a loaded machine)
            if pid_file.exists() and pid_file.read_text():
                break
            time.sleep(0.1)
        child_pid = int(pid_file.read_text())
        os.kill(child_pid, 0)  # alive while its parent is
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        stat = Path(f"/proc/{child_pid}/stat")
        for _ in range(300):
            try:
                os.kill(child_pid, 0)
            except ProcessLookupError:
                break
            if stat.exists() and stat.read_text().split(")")[-1].split()[0] == "Z":
                break  # exited; a PID 1 that does not reap leaves it a zombie
            time.sleep(0.1)
        else:
            os.kill(child_pid, signal.SIGKILL)
            pytest.fail("the child outlived its parent by 30 s")
    finally:
        if parent.poll() is None:
            parent.kill()


def test_a_wrong_engine_or_cluster_is_refused_before_anything_flies(tmp_path: Path) -> None:
    """ray.init would wait minutes on an address nobody answers at: refused in seconds, and
    nothing written."""
    import socket

    from app.verify.bench.engine import check_engine

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nobody listens there
    with pytest.raises(SystemExit, match="no Ray cluster answers"):
        B.run(None, tmp_path / "out", quick=True, engine="ray", address=f"127.0.0.1:{port}", progress=False)
    assert not (tmp_path / "out").exists()
    with pytest.raises(SystemExit, match="expected HOST:PORT"):
        check_engine("ray", "nohost")
    with pytest.raises(SystemExit, match="for --engine ray"):
        check_engine("local", "127.0.0.1:6379")
    with pytest.raises(SystemExit, match="expected one of"):
        check_engine("dask", None)
