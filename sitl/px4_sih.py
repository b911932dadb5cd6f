"""PX4 SITL with its SIH quadrotor (no Gazebo), started fresh for each flight, and rnav flown
against it as a user would (``rnav fly --config sim_mavlink --camera mock --world W``).

``python -m sitl.px4_sih --build PX4/build/px4_sitl_default --runs 20`` flies the missions
issue #15 names (empty, poles, forest, in turn), judges each from PX4's own log
(:mod:`sitl.px4log`: SIH's ground truth) and from rnav's summary (setpoint gaps, NMPC
steps over budget), prints one line per flight and writes everything as JSON. tests/px4
uses the same functions.

A fresh PX4 each time: parameters, dataman and the estimator start from PX4's defaults
(``run-sih.sh`` of ../shared/px4 does the same). One PX4 at a time: it sends to udp 14540.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.core.yamlio import resolve_profile
from sitl.px4log import judge_ulog, newest_ulog
from sitl.world import load_world

REPO = Path(__file__).resolve().parent.parent
WORLDS = ("empty", "poles", "forest")


@contextlib.contextmanager
def px4_sih(build: str | Path, log_path: Path, ready_timeout_s: float = 60.0) -> Iterator[subprocess.Popen[bytes]]:
    """A fresh PX4 SITL + SIH (``build`` is ``.../build/px4_sitl_default``), stopped on exit."""
    b = Path(build).resolve()
    rootfs = b / "rootfs"
    rootfs.mkdir(parents=True, exist_ok=True)
    for f in ("parameters.bson", "parameters_backup.bson", "dataman"):
        (rootfs / f).unlink(missing_ok=True)
    env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim")
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "wb") as out:
        proc = subprocess.Popen(
            [str(b / "bin" / "px4"), "-d"], cwd=rootfs, env=env, stdout=out, stderr=subprocess.STDOUT
        )
    try:
        t_end = time.monotonic() + ready_timeout_s
        while b"Ready for takeoff" not in log_path.read_bytes():
            if proc.poll() is not None or time.monotonic() > t_end:
                raise RuntimeError(f"PX4 SIH not ready after {ready_timeout_s:.0f} s; see {log_path}")
            time.sleep(0.2)
        yield proc
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(3)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(3)


def _gcs_link(gcs_port: int) -> Any:
    """A pymavlink connection on PX4's ground-station link (udp ``gcs_port``), as system 254."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    return mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=254, dialect="common")


def wait_px4(what: str, timeout_s: float, gcs_port: int = 14550) -> float | None:
    """Wait until PX4's heartbeat on its ground-station link (udp ``gcs_port``) says ``what``
    (``offboard``: armed in OFFBOARD; ``disarmed``); the seconds it took, None on timeout."""
    from pymavlink import mavutil

    main_offboard = mavutil.px4_map["OFFBOARD"][1]
    conn = _gcs_link(gcs_port)
    t0 = time.monotonic()
    try:
        while time.monotonic() < t0 + timeout_s:
            hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if hb is None or hb.autopilot != mavutil.mavlink.MAV_AUTOPILOT_PX4:
                continue
            armed = bool(hb.base_mode & 128)
            if what == "offboard" and armed and (hb.custom_mode >> 16) & 0xFF == main_offboard:
                return time.monotonic() - t0
            if what == "disarmed" and not armed:
                return time.monotonic() - t0
        return None
    finally:
        conn.close()


def set_px4_params(params: dict[str, float], timeout_s: float = 10.0, gcs_port: int = 14550) -> None:
    """Set PX4 parameters over its ground-station link (udp ``gcs_port``), as QGroundControl
    would, each confirmed by PX4's PARAM_VALUE echo (floats only: SIH's and MPC_'s are)."""
    from pymavlink import mavutil

    conn = _gcs_link(gcs_port)
    try:
        if conn.wait_heartbeat(timeout=timeout_s) is None:
            raise RuntimeError(f"no PX4 heartbeat on udp {gcs_port} in {timeout_s:.0f} s")
        for name, value in params.items():
            t_end = time.monotonic() + timeout_s
            while True:
                if time.monotonic() > t_end:
                    raise RuntimeError(f"PX4 did not confirm {name} = {value} in {timeout_s:.0f} s")
                conn.mav.param_set_send(
                    conn.target_system,
                    conn.target_component,
                    name.encode(),
                    float(value),
                    mavutil.mavlink.MAV_PARAM_TYPE_REAL32,
                )
                echo = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
                if echo is not None and echo.param_id == name and math.isclose(echo.param_value, value, rel_tol=1e-6):
                    break
    finally:
        conn.close()


@dataclass
class Flight:
    """One rnav flight against PX4: rnav's exit code and summary, PX4's verdict."""

    world: str
    rc: int
    summary: dict[str, Any]
    verdict: dict[str, Any]
    signal_t_s: float | None = None
    disarm_after_rnav_s: float | None = None  # PX4 disarmed this long after rnav exited

    def line(self) -> str:
        v, s = self.verdict, self.summary
        rt = s.get("realtime") or {}
        gap = (rt.get("setpoint_gap_ms") or {}).get("p99.9")
        return (
            f"{self.world:7s} rc={self.rc} {s.get('mission_state', '?'):8s} goal={s.get('reached_goal')} "
            f"h_min={v.get('offboard_min_true_height_m', math.nan):.2f} m "
            f"ground={v.get('on_ground_offboard_s', math.nan):.2f} s "
            f"clear={v.get('min_clearance_m', math.nan):.2f} m disarmed={v.get('ended_disarmed')} "
            f"after={v.get('mode_after_offboard')} fs={v.get('failsafe_after_last_setpoint_s', math.nan):.3f} s "
            f"over_budget={rt.get('nmpc_over_budget')} late={rt.get('nmpc_late')} "
            f"gap_p99.9={gap} ms bridged={rt.get('bridged_sends')} "
            f"disarm_after_rnav={self.disarm_after_rnav_s}"
        )


def fly_px4(
    build: str | Path,
    world: str,
    out_dir: Path,
    mission: str = "default",
    config: str = "sim_mavlink",
    extra_config: str | None = None,
    signal_after_offboard_s: tuple[signal.Signals, float] | None = None,
    timeout_s: float = 240.0,
) -> Flight:
    """Start a fresh PX4 SIH, run ``rnav fly`` against it (its own process), stop PX4, judge its log.

    ``extra_config``: YAML merged over ``config`` (written next to the record).
    ``signal_after_offboard_s``: (signal, s): send it to rnav that long after PX4 reports OFFBOARD.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = config
    if extra_config is not None:
        import yaml

        merged = _merge(
            yaml.safe_load(resolve_profile(config, REPO / "config").read_text()) or {}, yaml.safe_load(extra_config)
        )
        p = out_dir / "config.yaml"
        p.write_text(yaml.safe_dump(merged))
        cfg = str(p)
    t0 = time.time()
    sig_t: float | None = None
    with px4_sih(build, out_dir / "px4.log"):
        cmd = [
            *(sys.executable, "-m", "app", "fly", "--mission", mission, "--config", cfg),
            *("--camera", "mock", "--world", world, "--out", str(out_dir / "flights"), "-q", "--no-report"),
        ]
        with open(out_dir / "rnav.log", "wb") as log:
            proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
            try:
                if signal_after_offboard_s is not None:
                    sig, after = signal_after_offboard_s
                    wait_px4("offboard", 90.0)
                    time.sleep(after)
                    sig_t = time.time()
                    proc.send_signal(sig)
                rc = proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                rc = proc.wait()
            # After rnav: PX4 alone (its failsafe after a SIGKILL: return, land; its landing
            # detection, which can take tens of seconds when the estimate drifts up on the ground).
            disarm_after_rnav_s = wait_px4("disarmed", 90.0)
    summaries = sorted((out_dir / "flights").rglob("summary.json"))
    summary = json.loads(summaries[-1].read_text()) if summaries else {}
    ulg = newest_ulog(build, t0)
    verdict = judge_ulog(ulg, load_world(world)).as_dict() if ulg is not None else {}
    f = Flight(world, rc, summary, verdict, sig_t, disarm_after_rnav_s)
    (out_dir / "flight.json").write_text(json.dumps(f.__dict__, indent=1, default=str))
    return f


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--build", default=os.environ.get("PX4_BUILD"), help="PX4's build/px4_sitl_default")
    ap.add_argument("--runs", type=int, default=3, help="flights, cycling through --worlds")
    ap.add_argument("--worlds", nargs="+", default=list(WORLDS))
    ap.add_argument("--out", type=Path, default=Path("out/px4"))
    ap.add_argument("--json", type=Path, default=None, help="default: OUT/px4_runs.json")
    ap.add_argument(
        "--extra-config", default=None, help="YAML merged over the settings, e.g. 'runtime: {background_nice: 0}'"
    )
    a = ap.parse_args(argv)
    if not a.build:
        ap.error("--build (or PX4_BUILD) names PX4's build/px4_sitl_default")
    flights = []
    for i in range(a.runs):
        world = a.worlds[i % len(a.worlds)]
        f = fly_px4(a.build, world, a.out / f"{i:02d}_{world}", extra_config=a.extra_config)
        flights.append(f)
        print(f"{i:2d} {f.line()}", flush=True)
    agg = aggregate(flights)
    print(json.dumps(agg, indent=1))
    path = a.json or a.out / "px4_runs.json"
    path.write_text(json.dumps({"aggregate": agg, "flights": [f.__dict__ for f in flights]}, indent=1, default=str))
    return 0


def aggregate(flights: list[Flight]) -> dict[str, Any]:
    """The figures of issue #15's "done when" over ``flights``."""

    def vals(key: str, src: str = "verdict") -> list[Any]:
        return [getattr(f, src).get(key) for f in flights]

    rts = [f.summary.get("realtime") or {} for f in flights]
    steps = sum(r.get("nmpc_steps") or 0 for r in rts)
    over = sum((r.get("nmpc_over_budget") or 0.0) * (r.get("nmpc_steps") or 0) for r in rts)
    late = sum((r.get("nmpc_late") or 0.0) * (r.get("nmpc_steps") or 0) for r in rts)
    gaps = [(r.get("setpoint_gap_ms") or {}).get("p99.9") for r in rts]
    gaps = [g for g in gaps if g is not None]
    return {
        "flights": len(flights),
        "reached_goal": sum(bool(f.summary.get("reached_goal")) for f in flights),
        "took_off": sum(f.summary.get("mission_state") not in (None, "failed") for f in flights),
        "ended_disarmed": sum(bool(v) for v in vals("ended_disarmed")),
        "min_true_height_offboard_m": min(
            (v for v in vals("offboard_min_true_height_m") if v is not None), default=None
        ),
        "on_ground_offboard_s": sum(v or 0.0 for v in vals("on_ground_offboard_s")),
        "min_true_clearance_m": min((v for v in vals("min_clearance_m") if v is not None), default=None),
        "nmpc_over_budget": over / steps if steps else None,
        "nmpc_late": late / steps if steps else None,
        "setpoint_gap_p99_9_ms_worst": max(gaps, default=None),
        "height_offset_at_arming_m": [round(v, 2) for v in vals("height_estimate_offset_at_arming_m") if v is not None],
    }


if __name__ == "__main__":
    sys.exit(main())
