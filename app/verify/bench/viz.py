"""``rnav bench viz``: what the rerun view costs a flight (logging on against off, same run).

Two measurements, each flown ``repeats`` times with the view off and on, alternately, the
default mission in the default world (realistic simulator, seed 0):

- lock-step: wall time over simulated time (the view's thread works beside the flight;
  lock-step it never drops, so its whole cost shows);
- both also with the link rates of config/jetson.yaml (images 2 Hz, steps 10 Hz; the default: 5 Hz, 10 Hz), for
  the bytes a viewer's link carries per second of flight and what the view costs there;
- real time against the mock autopilot (``rnav sim --realtime``): the control step's wall
  time, p99 over the flight (``nmpc_ms``, the step the control loop waits for), the setpoint
  gaps (p99, p99.9), the fraction of steps over budget, and what the view dropped;
- with the view on, its logging thread's CPU time per second of flight (the share of a core
  it takes from the rest, through the GIL: steadier than the real-time figures on a loaded
  machine).

Reported: the medians over the repeats, and on / off ratios.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from app.fly import realtime_figures
from app.mission import load_mission
from app.settings import Settings, load_settings
from app.simulate import fly_simulated
from app.verify.bench.common import machine, table, write_json
from sitl.world import load_world

FIGURES = (
    "wall_over_sim",
    "step_ms_p99",
    "gap_ms_p99",
    "gap_ms_p99_9",
    "over_budget",
    "dropped",
    "view_cpu_ms_per_flight_s",
    "mb_per_flight_s",
)
LINK_RATES = {"frame_hz": 2.0, "step_hz": 10.0}  # config/jetson.yaml's, for a radio link


def _fly(settings: Settings, realtime: bool, rrd: Path | None, rates: dict[str, float] | None = None) -> dict[str, Any]:
    s = settings if rrd is None else settings.with_overrides({"viz": {"rerun": str(rrd), **(rates or {})}})
    views: list[Any] = []
    t0 = time.perf_counter()
    res = fly_simulated(
        s,
        load_mission("default"),
        load_world("forest"),
        seed=0,
        realtime=realtime,
        setup=lambda _sim, _d, _c, rt, _clk: views.append(rt.view),
    )
    wall = time.perf_counter() - t0
    sim_s = res.outcome.t_end_s - res.outcome.t_start_s
    rt = realtime_figures(res.recorder, res.outcome, s)
    view = views[0] if views else None
    return {
        "reached_goal": res.summary.reached_goal,
        "wall_over_sim": wall / sim_s if sim_s > 0 else None,
        "step_ms_p99": rt.nmpc_ms_p99,
        "gap_ms_p99": rt.setpoint_gap_ms["p99"],
        "gap_ms_p99_9": rt.setpoint_gap_ms["p99.9"],
        "over_budget": rt.nmpc_over_budget,
        "dropped": None if view is None else view.dropped,
        "view_cpu_ms_per_flight_s": None if view is None or sim_s <= 0 else view.cpu_s / sim_s * 1e3,
        "logged": None if view is None else view.logged,
        "rrd_mb": None if rrd is None or not rrd.exists() else rrd.stat().st_size / 1e6,
        "mb_per_flight_s": None if rrd is None or not rrd.exists() or sim_s <= 0 else rrd.stat().st_size / 1e6 / sim_s,
    }


def _median(runs: list[dict[str, Any]], key: str) -> float | None:
    vals = [r[key] for r in runs if r[key] is not None]
    return statistics.median(vals) if vals else None


def run(
    json_path: str | None, repeats: int = 3, config: str = "sim", modes: tuple[str, ...] = ("lockstep", "realtime")
) -> dict[str, Any]:
    if not modes or set(modes) - {"lockstep", "realtime"}:
        raise SystemExit(f"rnav bench viz: --only {','.join(modes)}: expected lockstep and/or realtime")
    settings = load_settings(config).with_overrides({"sim": {"realism": "realistic"}})
    out: dict[str, Any] = {"machine": machine(), "repeats": repeats, "mission": "default", "world": "forest"}
    with tempfile.TemporaryDirectory() as tmp:
        for mode, realtime in [(m, m == "realtime") for m in modes]:
            runs: dict[str, list[dict[str, Any]]] = {"off": [], "on": [], "on_link_rates": []}
            for i in range(repeats):
                for which in runs:
                    rrd = Path(tmp) / f"{mode}-{which}-{i}.rrd" if which != "off" else None
                    r = _fly(settings, realtime, rrd, LINK_RATES if which == "on_link_rates" else None)
                    runs[which].append(r)
                    print(f"  {mode:8} {which:3} run {i + 1}/{repeats}: {_line(r)}", flush=True)
            out[mode] = {
                w: {"runs": rs, **{k: _median(rs, k) for k in rs[0] if k != "reached_goal"}} for w, rs in runs.items()
            }
            off, on = out[mode]["off"], out[mode]["on"]
            out[mode]["ratio_on_off"] = {
                k: (on[k] / off[k]) if on[k] and off[k] else None
                for k in ("wall_over_sim", "step_ms_p99", "gap_ms_p99", "gap_ms_p99_9")
            }
    print(render_table(out))
    write_json(json_path, out)
    return out


def render_table(out: dict[str, Any]) -> str:
    """The medians of a run's JSON (:func:`run`) as a table: off, on, ratio, on at link rates."""
    rows = []
    for mode in [m for m in ("lockstep", "realtime") if m in out]:
        m = out[mode]
        link = m.get("on_link_rates", {})
        for k in FIGURES:
            off, on, ratio = m["off"].get(k), m["on"].get(k), m["ratio_on_off"].get(k)
            if off is None and on is None:
                continue
            rows.append([mode, k, _fmt(off), _fmt(on), _fmt(ratio), _fmt(link.get(k))])
    return table(rows, ["flight", "figure (median)", "view off", "view on", "on / off", "on, images 2 Hz"])


def _fmt(x: Any) -> str:
    return "-" if x is None else f"{x:.3g}" if isinstance(x, float) else str(x)


def _line(r: dict[str, Any]) -> str:
    return ", ".join(f"{k} {_fmt(v)}" for k, v in r.items() if v is not None)
