"""rnav's command line: ``rnav sim | report | ...`` (``rnav --help``)."""

from __future__ import annotations

import argparse
import itertools
import logging
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app import __version__
from app.core.perception.depth_net import DepthNetError
from app.core.yamlio import FieldError, InputError
from app.records.summary import FlightSummary
from drivers.base import CameraError, FlightControllerError

if TYPE_CHECKING:
    from app.settings import Settings

log = logging.getLogger("rnav")


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING if verbose == 0 else (logging.INFO if verbose == 1 else logging.DEBUG)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def _print_summary(s: FlightSummary, folder: Path) -> None:
    def f(x: Any, fmt: str = ".2f") -> str:
        return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)

    on_ground = s.ground_contact_s
    how = f", {s.realism}" if s.realism else ""
    print(f"\n{s.world} / {s.mission} at {s.cruise_speed_m_s:g} m/s, seed {s.seed}{how}: {s.verdict()}")
    print(f"  mission end      {s.mission_state} {s.mission_reason}".rstrip())
    print(f"  min clearance    {f(s.min_clearance_m)} m (body sphere to obstacle surfaces, ground truth)")
    print(f"  min CBF h        {f(s.min_cbf)} m^2")
    print(f"  min height       {f(s.min_height_m)} m above the take-off ground, {f(on_ground)} s on it")
    if s.achieved_speed_m_s is not None:
        prec = s.risk_point_precision
        print(
            f"  cruise speed     {f(s.achieved_speed_m_s)} m/s flown (commanded {s.cruise_speed_m_s:g}); "
            f"risk points on a real surface {f(None if prec is None else 100 * prec, '.0f')} %"
        )
        if s.false_abort:
            print("  false abort      aborted as unsafe where the ground truth shows a free way")
    print(
        f"  flight           {f(s.flight_time_s, '.1f')} s, {f(s.path_length_m, '.1f')} m, "
        f"max {f(s.max_speed_m_s)} m/s, mean {f(s.mean_speed_m_s)} m/s"
    )
    n, p = s.nmpc_ms, s.perception_ms
    print(f"  NMPC step        median {f(n.median, '.3f')} ms, p95 {f(n.p95, '.3f')} ms, max {f(n.max, '.3f')} ms")
    print(f"  perception       median {f(p.median, '.3f')} ms, p95 {f(p.p95, '.3f')} ms")
    if s.wall_over_sim is not None:
        print(f"  wall / sim time  {f(s.wall_time_s, '.1f')} s / {f(s.sim_time_s, '.1f')} s = {f(s.wall_over_sim)}")
    if s.faults:
        print(f"  faults           {', '.join(s.faults)}")
    print(f"  wrote            {folder}/summary.json, flight.csv, record.json, report.png")


def _progress_bar(mission: Any, quiet: bool) -> tuple[Any, Any]:
    """A tqdm bar over the path's length, and the runtime's progress callback that moves it."""
    from tqdm import tqdm

    path = mission.path_m()
    total = float(sum(math.dist(a, b) for a, b in itertools.pairwise(path)))
    bar = tqdm(
        total=round(total, 1),
        unit="m",
        desc="flying",
        disable=quiet,
        file=sys.stderr,
        bar_format="{desc} {percentage:3.0f}%|{bar:20}| {n:.1f}/{total:.1f} m {postfix}",
    )

    def progress(p: Any) -> None:
        bar.n = round(max(0.0, min(total, total - p.dist_to_goal_m)), 1)
        ttc = "inf" if not math.isfinite(p.min_ttc_s) else f"{p.min_ttc_s:.1f}s"
        bar.set_postfix_str(f"t={p.t_s:5.1f}s {p.state.value:<9} v={p.speed_m_s:4.1f}m/s ttc={ttc} pts={p.n_points}")

    return bar, progress


def _link_latest(out: Path, run_name: str) -> None:
    """``out/latest`` -> the newest run folder (where links work)."""
    latest = out / "latest"
    try:
        if latest.is_symlink() or latest.exists():
            latest.unlink()
        latest.symlink_to(run_name)
    except OSError:
        pass


def cmd_sim(args: argparse.Namespace) -> int:
    from app.mission import load_mission
    from app.settings import load_settings
    from app.simulate import fly_simulated, save, with_realism
    from sitl.world import load_world

    settings = with_rerun(with_realism(load_settings(args.config), args.ideal), args.rerun)
    mission = load_mission(args.mission)
    if args.speed is not None:
        if not 0 < args.speed <= 15:
            raise InputError("--speed", "argument", [FieldError("speed", "must be in (0, 15] m/s")])
        mission = mission.with_speed(args.speed)
    world = load_world(args.world, seed_override=args.world_seed)
    label_world = Path(args.world).stem
    label_mission = Path(args.mission).stem
    run_name = (
        args.run_name or f"{time.strftime('%Y%m%d-%H%M%S')}-{label_world}-{mission.cruise_speed_m_s:g}ms-s{args.seed}"
    )
    if args.autopilot == "mavlink":
        from app.fly import fly_against_mock_px4
        from app.records.report import report_folder

        folder = Path(args.out) / run_name
        summary = fly_against_mock_px4(
            settings, mission, args.world, folder, seed=args.seed, mission_label=label_mission
        )
        if not args.no_report:
            report_folder(folder)
        _print_summary(summary, folder)
        return 0 if summary.safe_success else 3
    bar, progress = _progress_bar(mission, args.quiet)
    res = fly_simulated(
        settings,
        mission,
        world,
        seed=args.seed,
        realtime=args.realtime,
        progress=progress,
        mission_label=label_mission,
        world_label=label_world,
    )
    bar.close()
    run_name = (
        args.run_name or f"{time.strftime('%Y%m%d-%H%M%S')}-{label_world}-{mission.cruise_speed_m_s:g}ms-s{args.seed}"
    )
    folder = Path(args.out) / run_name
    save(res, folder, report=not args.no_report)
    _link_latest(Path(args.out), run_name)
    _print_summary(res.summary, folder)
    ok = res.summary.safe_success
    return 0 if ok else 3


def cmd_fly(args: argparse.Namespace) -> int:
    from app.fly import fly
    from app.mission import load_mission
    from app.records.report import report_folder
    from app.settings import load_settings

    settings = with_rerun(load_settings(args.config), args.rerun)
    mission = load_mission(args.mission)
    if args.camera == "mock":
        settings = settings.with_overrides({"perception": {"depth_net": {"backend": "simulated"}}})
    folder = Path(args.out) / (args.run_name or time.strftime("%Y%m%d-%H%M%S"))

    def progress(p: Any) -> None:
        if not args.quiet:
            print(
                f"t={p.t_s:7.1f}s {p.state.value:<17} pos=({p.p_world_m[0]:6.1f},{p.p_world_m[1]:6.1f},"
                f"{p.p_world_m[2]:6.1f}) v={p.speed_m_s:4.1f} m/s to goal {p.dist_to_goal_m:5.1f} m "
                f"points {p.n_points} {p.action}",
                flush=True,
            )

    _summary, outcome = fly(
        settings,
        mission,
        folder,
        camera=args.camera,
        world=args.world,
        camera_file=Path(args.camera_file) if args.camera_file else None,
        progress=progress,
        mission_label=Path(args.mission).stem,
    )
    if not args.no_report:
        report_folder(folder)
    print(f"mission {outcome.state.value} {outcome.reason}; record in {folder}")
    return 0 if outcome.state.value == "done" else 3


def cmd_serve(args: argparse.Namespace) -> int:
    from app.service.api import ServiceConfigError, serve
    from app.settings import load_settings
    from drivers.clock import run

    settings = load_settings(args.config)
    over: dict[str, Any] = {}
    if args.host:
        over["bind_host"] = args.host
    if args.port:
        over["port"] = args.port
    if args.data_dir:
        over["data_dir"] = args.data_dir
    if over:
        settings = settings.with_overrides({"service": over})
    try:
        run(
            lambda clock: serve(settings, clock),
            lockstep=False,
            switch_interval_s=settings.runtime.gil_switch_interval_s,
            background_nice=settings.runtime.background_nice,
        )
    except ServiceConfigError as e:
        print(f"rnav serve: {e}", file=sys.stderr)
        return 2
    return 0


def cmd_mission(args: argparse.Namespace) -> int:
    import ssl

    import httpx

    path = Path(args.file)
    try:
        data = path.read_bytes()
    except OSError as e:
        print(f"rnav mission upload: {path}: {e.strerror}", file=sys.stderr)
        return 2
    headers = {"content-type": "application/x-yaml"}
    token = args.token or os.environ.get("RNAV_TOKEN")
    if token:
        headers["authorization"] = f"Bearer {token}"
    tls = ssl.create_default_context(cafile=args.ca)
    if args.cert:
        tls.load_cert_chain(args.cert, args.key)  # mutual TLS
    base = args.to.rstrip("/")
    with httpx.Client(headers=headers, timeout=10.0, verify=tls) as client:
        try:
            r = client.post(base + "/missions", content=data)
        except httpx.HTTPError as e:
            print(f"rnav mission upload: {args.to}: {e}", file=sys.stderr)
            return 4
        if r.status_code == 201:
            body = r.json()
            print(f"uploaded {path} as mission {body['id']} ({body['name']}, {body['waypoints']} waypoints)")
            if args.start:
                s = client.post(f"{base}/missions/{body['id']}/start")
                print(f"start: HTTP {s.status_code} {s.text}")
                return 0 if s.status_code == 202 else 3
            return 0
    try:
        detail = r.json()
    except ValueError:
        detail = {"error": r.text}
    print(f"rnav mission upload: HTTP {r.status_code}: {detail.get('error', detail)}", file=sys.stderr)
    for e in detail.get("errors", []) if isinstance(detail, dict) else []:
        print(f"  - {e.get('field')}: {e.get('reason')}", file=sys.stderr)
    return 3


def with_rerun(settings: Settings, target: str | None) -> Settings:
    """``--rerun TARGET``: the flight's view goes there (``viz.rerun``)."""
    if target is None:
        return settings
    from app.settings import RERUN_TARGET_HELP, check_rerun_target

    try:
        check_rerun_target(target)
    except ValueError:
        raise InputError("--rerun", "argument", [FieldError("rerun", f"expected {RERUN_TARGET_HELP}")]) from None
    return settings.with_overrides({"viz": {"rerun": target}})


def cmd_view(args: argparse.Namespace) -> int:
    from app.records.report import load_record
    from app.records.rerun_view import RerunView
    from app.settings import Settings, load_settings
    from app.viewer import replay

    folder = Path(args.record)
    if not (folder / "flight.csv").exists() or not (folder / "record.json").exists():
        print(
            f"rnav view: {folder} has no flight.csv and record.json (expected a flight record folder)", file=sys.stderr
        )
        return 2
    target = args.rerun or str(folder / "view.rrd")
    settings = with_rerun(load_settings(args.config), target)
    _cols, record, summary = load_record(folder)
    flown = Settings.model_validate(record["meta"]["settings"]) if "settings" in record.get("meta", {}) else settings
    lockstep = bool(summary.lockstep) if summary is not None and summary.lockstep is not None else True
    view = RerunView(
        target,
        settings.viz,
        flown.camera.camera_intrinsics(),
        flown.camera.camera_extrinsics(),
        lockstep=True,  # a replay is never in a hurry: nothing is dropped
        recording_id=folder.name,
        timeline="sim_time" if lockstep else "flight_time",
    )
    done = replay(folder, view, images=not args.no_images)
    view.close()
    print(
        f"rnav view: {done.steps} control steps, {done.plans} plans, {done.frames} frames "
        f"{'rendered again from the world' if done.images else '(no world in the record: no images)'}, "
        f"{done.events} events -> {target}"
    )
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from app.records.report import load_record, render_report

    folder = Path(args.record)
    if not (folder / "flight.csv").exists():
        print(f"rnav report: {folder} has no flight.csv (expected a flight record folder)", file=sys.stderr)
        return 2
    cols, record, summary = load_record(folder)
    out = render_report(cols, record, summary, Path(args.out) if args.out else folder / "report.png")
    if summary is not None:
        _print_summary(summary, folder)
    print(f"wrote {out}")
    return 0


def cmd_perception(args: argparse.Namespace) -> int:
    from app.records.perception_debug import run_debug
    from app.settings import load_settings

    settings = load_settings(args.config)
    pose = tuple(float(x) for x in args.pose.split(","))
    if len(pose) not in (4, 5):
        raise InputError("--pose", "argument", [FieldError("pose", "expected north,east,down,yaw_deg[,pitch_deg]")])
    frame = Path(args.frame) if args.frame else None
    for p in run_debug(settings, Path(args.out), args.world, pose, frame, args.seed):
        print(f"wrote {p}")
    return 0


def _bench_flights(args: argparse.Namespace) -> None:
    from app.verify.bench.flights import run as run_f

    only: dict[str, list[Any]] = {}
    for item in args.only:
        field, _, vals = item.partition("=")
        if field not in ("world_types", "speeds", "controllers", "conditions") or not vals:
            raise SystemExit(
                f"rnav bench flights: --only {item!r}: expected FIELD=A,B with FIELD one of "
                "world_types, speeds, controllers, conditions"
            )
        only[field] = [float(v) for v in vals.split(",")] if field == "speeds" else vals.split(",")
    run_f(
        args.json,
        args.out,
        args.workers,
        quick=args.quick,
        seeds=args.seeds,
        only=only,
        base_config=args.config,
        engine=args.engine,
        address=args.address,
    )


def cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "render":
        from app.verify.bench.render import run

        run(args.json, frames=args.frames)
        return 0
    if args.what == "nmpc":
        from app.verify.bench.nmpc import run as run_n

        run_n(args.json, quick=args.quick)
        return 0
    if args.what == "perception":
        from app.verify.bench.perception import run as run_p

        run_p(args.json, quick=args.quick, network=not args.no_network)
        return 0
    if args.what == "sim":
        from app.verify.bench.sim_speed import run as run_s

        worlds = tuple(x for item in args.only for x in item.split(",")) or None
        run_s(args.json, worlds=worlds, repeats=args.repeats or (1 if args.quick else 3))
        return 0
    if args.what == "flights":
        _bench_flights(args)
        return 0
    if args.what == "viz":
        from app.verify.bench.viz import run as run_v

        modes = tuple(x for item in args.only for x in item.split(",")) or ("lockstep", "realtime")
        run_v(args.json, repeats=args.repeats or (1 if args.quick else 3), modes=modes)
        return 0
    if args.what == "golden":
        from app.verify.bench.golden import run as run_g

        out = args.out if args.out != "out/bench/flights" else "out/bench/golden"
        return run_g(Path(out), Path(args.check) if args.check else None, only=1 if args.quick else None)
    if args.what == "faults":
        from app.verify.bench.faults import WORLDS
        from app.verify.bench.faults import run as run_faults

        # --only NAME,NAME picks faults, --only worlds=A,B the worlds.
        picks = [item for item in args.only if not item.startswith("worlds=")]
        worlds = [w for item in args.only if item.startswith("worlds=") for w in item[len("worlds=") :].split(",")]
        for w in worlds:
            if w not in WORLDS:
                raise SystemExit(f"rnav bench faults: --only worlds={w}: unknown world; one of {', '.join(WORLDS)}")
        run_faults(
            args.json,
            quick=args.quick,
            seeds=args.seeds,
            out_dir=args.out if args.out != "out/bench/flights" else "out/bench/faults",
            only=[x for item in picks for x in item.split(",")] or None,
            workers=args.workers,
            engine=args.engine,
            address=args.address,
            worlds=worlds or None,
        )
        return 0
    raise SystemExit(f"rnav bench: unknown benchmark {args.what!r}")


def cmd_export_onnx(args: argparse.Namespace) -> int:
    from app.core.perception.depth_net import export_onnx, load_depth_anything

    w, h = (int(x) for x in args.input.lower().split("x"))
    model = load_depth_anything(Path(args.weights), args.encoder)
    out = export_onnx(model, Path(args.out), input_size=(w, h))
    print(f"wrote {out} (input {w}x{h} rounded to multiples of 14); use it with perception.depth_net.backend: onnx")
    return 0


def cmd_mock_px4(args: argparse.Namespace) -> int:
    from app.settings import load_settings
    from sitl.mock_px4 import serve
    from sitl.world import load_world, require_static

    settings = load_settings(args.config)
    world = require_static(load_world(args.world, seed_override=args.world_seed), args.world, "in rnav mock-px4")
    serve(
        settings.sim_spec(),
        world,
        args.seed,
        args.target,
        args.listen_port,
        Path(args.truth_log) if args.truth_log else None,
        args.duration,
        args.actuator_control,
    )
    return 0


def parse_seeds(text: str) -> tuple[int, ...]:
    """``N`` -> seeds 0..N-1; ``A-B`` -> A..B inclusive (argparse type of ``--seeds``)."""
    a, sep, b = text.partition("-")
    try:
        lo, hi = (int(a), int(b)) if sep else (0, int(a) - 1)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: expected N (seeds 0..N-1) or A-B (inclusive)") from None
    if lo < 0 or hi < lo:
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: expected N >= 1, or A-B with 0 <= A <= B")
    return tuple(range(lo, hi + 1))


def _add_sim_parser(sub: Any) -> None:
    s = sub.add_parser("sim", help="fly a mission in the built-in simulator")
    s.add_argument(
        "--world",
        default="forest",
        help="world file or shipped name (forest, poles, soccer_goal, indoor, empty)",
    )
    s.add_argument("--mission", default="default", help="mission file or name in config/missions")
    s.add_argument("--config", default="sim", help="settings file or profile name in config/ (default: sim)")
    s.add_argument(
        "--seed", type=int, default=0, help="sensor noise, network distortion, wind and the realistic errors' draw"
    )
    s.add_argument(
        "--ideal",
        action="store_true",
        help="the ideal simulator: the true state, a prompt camera, the plant as modelled (default: realistic, "
        "sim.realism; a settings file that sets sim.realism decides)",
    )
    s.add_argument("--world-seed", type=int, default=None, help="replace the forest generators' seed")
    s.add_argument("--out", default="out", help="parent folder of the run folder (default: out)")
    s.add_argument("--run-name", default=None, help="name of the run folder (default: time-world-speed-seed)")
    s.add_argument("--speed", type=float, default=None, help="cruise speed override, m/s")
    s.add_argument("--realtime", action="store_true", help="wall-clock pace instead of lock-step")
    s.add_argument(
        "--autopilot",
        choices=["builtin", "mavlink"],
        default="builtin",
        help="builtin: in-process mock drone; mavlink: MAVSDK against `rnav mock-px4`",
    )
    s.add_argument("--no-report", action="store_true", help="skip report.png")
    s.add_argument("--rerun", default=None, metavar="TARGET", help=RERUN_HELP)
    s.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_sim)


def _add_fly_parser(sub: Any) -> None:
    f = sub.add_parser("fly", help="fly a mission on the real drivers (MAVSDK + RealSense)")
    f.add_argument("--mission", required=True, help="mission file or name in config/missions")
    f.add_argument("--config", default="default", help="settings file or profile (default, jetson, ...)")
    f.add_argument(
        "--camera",
        choices=["realsense", "mock"],
        default="realsense",
        help="mock: render --world at the autopilot's pose (PX4 SITL, rnav mock-px4)",
    )
    f.add_argument("--world", default=None, help="with --camera mock: the world the autopilot simulates")
    f.add_argument("--camera-file", default=None, help="play a RealSense recording (.db3/.bag) instead of the camera")
    f.add_argument("--out", default="out/flights", help="parent folder of the flight record")
    f.add_argument("--run-name", default=None)
    f.add_argument("--no-report", action="store_true")
    f.add_argument("--rerun", default=None, metavar="TARGET", help=RERUN_HELP)
    f.add_argument("-q", "--quiet", action="store_true")
    f.set_defaults(func=cmd_fly)


def _add_serve_parser(sub: Any) -> None:
    sv = sub.add_parser("serve", help="the companion-computer service: drivers, HTTP API, missions on command")
    sv.add_argument("--config", default="default", help="settings file or profile (jetson on the drone)")
    sv.add_argument("--host", default=None, help="override service.bind_host")
    sv.add_argument("--port", type=int, default=None, help="override service.port")
    sv.add_argument("--data-dir", default=None, help="override service.data_dir")
    sv.set_defaults(func=cmd_serve)


def _add_mission_parser(sub: Any) -> None:
    mi = sub.add_parser("mission", help="mission files on a running service")
    misub = mi.add_subparsers(dest="mission_command", required=True)
    up = misub.add_parser("upload", help="upload a mission YAML to `rnav serve`")
    up.add_argument("file", help="the mission file")
    up.add_argument("--to", default="http://127.0.0.1:8750", help="the service's URL")
    up.add_argument("--token", default=None, help="bearer token (or $RNAV_TOKEN)")
    up.add_argument("--start", action="store_true", help="start it right after the upload")
    up.add_argument("--ca", default=None, help="CA bundle for an HTTPS service")
    up.add_argument("--cert", default=None, help="client certificate (mutual TLS)")
    up.add_argument("--key", default=None, help="client key (mutual TLS)")
    up.set_defaults(func=cmd_mission)


def _add_perception_parser(sub: Any) -> None:
    pd = sub.add_parser("perception", help="the pipeline's intermediate images for one frame (like the paper's Fig. 2)")
    pd.add_argument("--world", default="forest", help="world to render the frame in")
    pd.add_argument("--pose", default="0,0,-1.5,0", help="north,east,down,yaw_deg[,pitch_deg] of the vehicle")
    pd.add_argument("--frame", default=None, help="a saved frame (.npz with rgb, depth_m[, rel]) instead")
    pd.add_argument("--config", default="sim", help="settings file or profile name")
    pd.add_argument("--seed", type=int, default=0)
    pd.add_argument("--out", default="out/perception", help="folder for perception.png and frame.npz")
    pd.set_defaults(func=cmd_perception)


def _add_bench_parser(sub: Any) -> None:
    b = sub.add_parser("bench", help="benchmarks (print a table, write JSON)")
    b.add_argument(
        "what",
        choices=["render", "perception", "nmpc", "sim", "flights", "faults", "golden", "viz"],
        help="which benchmark",
    )
    b.add_argument("--quick", action="store_true", help="a small subset (CI smoke test)")
    b.add_argument("--repeats", type=int, default=None, help="viz, sim: flights per case (default 3)")
    b.add_argument("--check", default=None, help="golden: compare against this golden.json (exit 1 if any differs)")
    b.add_argument("--no-network", action="store_true", help="perception: skip the depth-network timings")
    b.add_argument("--json", default=None, help="write the figures to this JSON file")
    b.add_argument("--frames", type=int, default=300, help="render: frames per world")
    b.add_argument(
        "--workers", type=int, default=None, help="flights, faults: worker processes (default: the core count)"
    )
    b.add_argument(
        "--engine",
        choices=["local", "ray"],
        default="local",
        help="flights, faults: where the lock-step flights run: local processes (default) or Ray "
        "(pip install -e '.[ray]')",
    )
    b.add_argument(
        "--address",
        default=None,
        help="flights, faults with --engine ray: join this Ray cluster (HEAD:6379 of `ray start --head`; "
        "default: a local one of --workers CPUs)",
    )
    b.add_argument("--config", default="sim", help="flights: base settings file or profile (default sim)")
    b.add_argument(
        "--out",
        default="out/bench/flights",
        help="flights: results folder (flights.jsonl resumes); faults: default out/bench/faults",
    )
    b.add_argument(
        "--seeds",
        type=parse_seeds,
        default=None,
        metavar="N|A-B",
        help="flights: seeds per cell, N (0..N-1) or an inclusive range A-B (tune on 0-999, report on others); "
        "faults: per fault (default 3; quick 1)",
    )
    b.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="FIELD=A,B",
        help="flights: restrict the grid, e.g. --only speeds=5,7 --only controllers=rnav (world_types, "
        "speeds, controllers, conditions); faults: --only camera_stop,sigkill --only worlds=dynamic_crossing; "
        "viz: lockstep or realtime",
    )
    b.set_defaults(func=cmd_bench)


def _add_mock_px4_parser(sub: Any) -> None:
    mp = sub.add_parser("mock-px4", help="a mock PX4 autopilot on MAVLink/UDP driving the simulator")
    mp.add_argument("--world", default="forest", help="world file or shipped name")
    mp.add_argument("--world-seed", type=int, default=None)
    mp.add_argument("--config", default="sim", help="settings (vehicle, simulator) file or profile")
    mp.add_argument("--seed", type=int, default=0)
    mp.add_argument("--target", default="127.0.0.1:14540", help="where to send MAVLink (PX4 SITL: 127.0.0.1:14540)")
    mp.add_argument("--listen-port", type=int, default=14580, help="local UDP port (PX4 SITL: 14580)")
    mp.add_argument("--truth-log", default=None, help="write the ground truth (JSON) here")
    mp.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    mp.add_argument(
        "--actuator-control",
        choices=["apply", "ignore"],
        default="apply",
        help="SET_ACTUATOR_CONTROL_TARGET: apply (mock) or ignore (as PX4 >= 1.14)",
    )
    mp.set_defaults(func=cmd_mock_px4)


def _add_export_onnx_parser(sub: Any) -> None:
    ex = sub.add_parser("export-onnx", help="export a local Depth Anything V2 checkpoint to ONNX")
    ex.add_argument("--weights", required=True, help="checkpoint folder (save_pretrained) or .safetensors")
    ex.add_argument("--encoder", choices=["vits", "vitb", "vitl"], default="vits")
    ex.add_argument("--input", default="420x238", help="network input WxH (multiples of 14)")
    ex.add_argument("--out", required=True, help="the .onnx file to write")
    ex.set_defaults(func=cmd_export_onnx)


RERUN_HELP = (
    "show the flight in rerun: FILE.rrd (a recording), spawn (a viewer here), serve (a gRPC server a viewer "
    "connects to), or a viewer's address rerun+http://HOST:9876/proxy (settings: viz)"
)


def _add_view_parser(sub: Any) -> None:
    v = sub.add_parser("view", help="a flight record in rerun (the live view's entities)")
    v.add_argument("record", help="a run folder (with flight.csv and record.json)")
    v.add_argument("--rerun", default=None, metavar="TARGET", help="where to (default: RECORD/view.rrd); " + RERUN_HELP)
    v.add_argument("--config", default="default", help="settings for the view's rates (viz)")
    v.add_argument("--no-images", action="store_true", help="do not render the camera images again")
    v.set_defaults(func=cmd_view)


def _add_report_parser(sub: Any) -> None:
    r = sub.add_parser("report", help="render a flight record's plots and summary")
    r.add_argument("record", help="a run folder (with flight.csv and record.json)")
    r.add_argument("--out", default=None, help="PNG to write (default: RECORD/report.png)")
    r.set_defaults(func=cmd_report)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rnav", description="Reactive collision avoidance for PX4 quadrotors (CBF-NMPC).")
    p.add_argument("--version", action="version", version=f"rnav {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    sub = p.add_subparsers(dest="command", required=True)
    _add_sim_parser(sub)
    _add_fly_parser(sub)
    _add_serve_parser(sub)
    _add_mission_parser(sub)
    _add_perception_parser(sub)
    _add_bench_parser(sub)
    _add_mock_px4_parser(sub)
    _add_export_onnx_parser(sub)
    _add_report_parser(sub)
    _add_view_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose)
    try:
        return int(args.func(args))
    except InputError as e:
        print(f"rnav: {e}", file=sys.stderr)
        return 2
    except DepthNetError as e:
        print(f"rnav: depth network: {e}", file=sys.stderr)
        return 2
    except (FlightControllerError, CameraError) as e:
        print(f"rnav: {e}", file=sys.stderr)
        return 4
    except KeyboardInterrupt:
        print("rnav: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
