"""The flight's view in rerun: `rnav sim --rerun`, `rnav view`, and the view's own rules
(targets, colours, a full queue in real time drops, never blocks).

Recordings are judged by rerun's own command line (tests/rerun_tools.py).
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

pytest.importorskip("rerun")

from app.__main__ import main
from app.records.rerun_view import IMAGE_SLOTS, ImageSlots, RerunView, ttc_colors
from app.settings import Settings, VizSettings, check_rerun_target, load_settings
from tests.rerun_tools import Viewer, entities, verify

# What a live view of a simulated flight holds (app/records/rerun_view.py), by archetype.
ENTITIES = {
    "/world": "ViewCoordinates",
    "/world/obstacles/cylinders": "Cylinders3D",
    "/world/mission": "LineStrips3D",
    "/world/vehicle": "Transform3D",
    "/world/vehicle/body": "Boxes3D",
    "/world/trail": "LineStrips3D",
    "/world/vehicle/camera": "Pinhole",
    "/world/vehicle/camera/rgb": "EncodedImage",
    "/world/vehicle/camera/depth": "DepthImage",
    "/world/vehicle/camera/network_depth": "Image",
    "/world/vehicle/camera/completed_depth": "DepthImage",
    "/world/vehicle/camera/ttc": "EncodedImage",
    "/world/vehicle/camera/selected": "Points2D",
    "/world/risk_points/completed": "Points3D",
    "/world/risk_points/raw": "Points3D",
    "/world/risk_memory": "Points3D",
    "/world/nmpc/predicted": "LineStrips3D",
    "/world/nmpc/reference": "LineStrips3D",
    "/plots/min_h_m2": "Scalars",
    "/plots/nu": "Scalars",
    "/plots/speed_m_s": "Scalars",
    "/plots/height_m": "Scalars",
    "/plots/nmpc_ms": "Scalars",
    "/plots/risk_points": "Scalars",
    "/plots/clearance_m": "Scalars",
    "/events": "TextLog",
}


def test_sim_poles_records_a_view_rerun_accepts_and_rnav_view_replays_the_same_entities(tmp_path: Path) -> None:
    rrd = tmp_path / "out.rrd"
    rc = main(["sim", "--world", "poles", "--rerun", str(rrd), "--out", str(tmp_path), "--run-name", "f", "-q"])
    assert rc == 0
    verify(rrd)
    live = entities(rrd)
    for path, kind in ENTITIES.items():
        assert path in live, f"{path} missing from the live view"
        assert kind in live[path][1], f"{path}: {live[path][1]}"
    # Decimated as configured (viz.frame_hz 5): ~5 images per simulated second, not 30.
    summary = (tmp_path / "f" / "summary.json").read_text()
    sim_s = float(re.search(r'"sim_time_s": ([0-9.]+)', summary).group(1))  # type: ignore[union-attr]
    frames = live["/world/vehicle/camera/rgb"][0]
    assert 2.5 * sim_s < frames < 6 * sim_s

    assert main(["view", str(tmp_path / "f")]) == 0
    replayed = tmp_path / "f" / "view.rrd"
    verify(replayed)
    again = entities(replayed)
    assert set(again) == set(live), set(again) ^ set(live)
    for path in ENTITIES:
        assert live[path][1] == again[path][1], path
    assert again["/world/vehicle/camera/rgb"][0] > 0.5 * frames


def test_view_without_images_and_a_wrong_target(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["view", str(tmp_path)]) == 2  # not a flight record
    assert "flight.csv" in capsys.readouterr().err
    assert main(["sim", "--world", "empty", "--rerun", "out.mp4", "--out", str(tmp_path), "-q"]) == 2
    err = capsys.readouterr().err
    assert "--rerun" in err and "FILE.rrd" in err
    assert not list(tmp_path.iterdir()), "nothing is flown for a wrong target"


def test_targets_and_settings() -> None:
    for ok in ("a/b.rrd", "spawn", "serve", "rerun+http://10.0.0.2:9876/proxy"):
        assert check_rerun_target(ok) == ok
    for bad in ("", "view.mp4", "http://host:9876"):
        with pytest.raises(ValueError, match="rerun target"):
            check_rerun_target(bad)
    with pytest.raises(ValidationError, match=r"viz\.rerun"):
        Settings.model_validate({"viz": {"rerun": "x.png"}})
    assert load_settings("default").viz.rerun is None  # off unless asked for


def test_ttc_colours_red_when_soon_blue_when_far() -> None:
    c = ttc_colors(np.array([0.0, 2.5, 5.0, np.inf, np.nan]))
    assert c.dtype == np.uint8 and c.shape == (5, 3)
    assert c[0][0] > 100 and c[0][0] > 2 * c[0][2]  # soon: red
    assert c[2][2] > 2 * c[2][0]  # far: blue
    assert (c[3] == c[2]).all() and (c[4] == c[2]).all()  # inf, NaN: as far
    img = ttc_colors(np.full((4, 6), 0.0))  # a TTC map: one colour per pixel
    assert img.shape == (4, 6, 3) and (img == c[0]).all()


def _camera() -> tuple[object, object]:
    s = Settings()
    return s.camera.camera_intrinsics(), s.camera.camera_extrinsics()


def _view(tmp_path: Path, lockstep: bool, queue: int = 4) -> RerunView:
    return RerunView(str(tmp_path / "v.rrd"), VizSettings(queue=queue), *_camera(), lockstep=lockstep)


def test_real_time_view_drops_when_its_logger_lags_and_never_blocks(tmp_path: Path) -> None:
    view = _view(tmp_path, lockstep=False)
    view._put("stall", 5.0)  # the logging process is stuck on this item
    time.sleep(0.5)  # (it has taken it off the queue)
    t0 = time.perf_counter()
    for i in range(50):
        view.points(float(i), np.zeros((1, 3)), np.ones(1), "raw")  # 1 Hz: none decimated
    returned_s = time.perf_counter() - t0
    assert view.dropped >= 50 - 4 - 1  # the queue holds 4 (and the feeder's one in hand)
    view.close()
    assert view.errors == 0 and view.logged >= 1
    verify(tmp_path / "v.rrd")
    assert returned_s < 2.5  # 50 calls behind a logger stuck for 5 s: none of them waited for it


def test_lockstep_view_keeps_everything_and_survives_a_failing_item(tmp_path: Path) -> None:
    view = _view(tmp_path, lockstep=True)
    view._put("fail")  # a bug in logging: counted, the flight goes on
    for i in range(40):  # 5 Hz, under the step rate: every one is kept
        view.points(i * 0.2, np.random.default_rng(i).normal(size=(3, 3)), np.ones(3), "completed")
    view.close()
    assert view.dropped == 0 and view.errors == 1 and view.cpu_s > 0
    got = entities(tmp_path / "v.rrd")
    assert got["/world/risk_points/completed"][0] == 40


def test_a_target_that_cannot_be_reached_fails_before_the_flight(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")  # a file where the recording's folder would be
    with pytest.raises(RuntimeError, match="rerun view"):
        RerunView(str(blocker / "v.rrd"), VizSettings(), *_camera(), lockstep=True)


def test_decimation_follows_the_flight_clock(tmp_path: Path) -> None:
    view = _view(tmp_path, lockstep=True)
    due = [view.frame_due(t) for t in np.arange(0, 2.0, 1 / 30)]  # a 30 Hz camera for 2 s
    steps = [view.step_due(t) for t in np.arange(0, 2.0, 1 / 200)]
    view.close()
    assert sum(due) == 10  # 5 Hz
    assert sum(steps) == 20  # 10 Hz


def test_a_flight_streams_to_a_viewer_at_an_address(tmp_path: Path) -> None:
    """viz.rerun = a viewer's address (the operator's machine): the flight connects and streams."""
    from app.simulate import fly_simulated
    from sitl.world import load_world
    from tests.missions import straight_north

    got = tmp_path / "viewer.rrd"
    mission = straight_north(14.0)
    with Viewer(got) as operator:
        s = load_settings("sim").with_overrides({"viz": {"rerun": operator.address}})
        res = fly_simulated(s, mission, load_world("poles"))
    assert res.summary.reached_goal
    seen = entities(got)  # a viewer's saved stream has no footer for `rrd verify`: what arrived is the test
    for path in ("/world/vehicle", "/world/vehicle/camera/rgb", "/world/nmpc/predicted", "/plots/nu", "/events"):
        assert path in seen, path


def test_image_slots_carry_a_frame_and_refuse_one_too_large() -> None:
    slots = ImageSlots.create(4096, 2)
    try:
        other = ImageSlots.attach(slots.name, 4096)  # as the logging process does
        rgb = np.arange(10 * 12 * 3, dtype=np.uint8).reshape(10, 12, 3)
        depth = np.linspace(0.3, 9.0, 120, dtype=np.float32).reshape(10, 12)
        layout = slots.write(1, (rgb, depth, None))
        assert layout is not None and layout[2] is None
        got = other.read(1, layout)
        np.testing.assert_array_equal(got[0], rgb)
        np.testing.assert_array_equal(got[1], depth)
        assert got[2] is None
        assert slots.write(0, (np.zeros(5000, np.uint8),)) is None  # does not fit: nothing written
        other.close()
    finally:
        slots.close(unlink=True)


def test_real_time_frames_go_through_shared_memory_and_drop_when_every_slot_is_out(tmp_path: Path) -> None:
    """Behind a stuck logger the slots run out: further frames are dropped at once; the ones
    in the slots are logged once it goes on."""
    intr, _ = _camera()
    view = _view(tmp_path, lockstep=False, queue=64)
    view._put("stall", 3.0)
    time.sleep(0.5)
    h, w = intr.height, intr.width
    rgb = np.full((h, w, 3), 120, np.uint8)
    depth = np.full((h, w), 4.0, np.float32)
    t0 = time.perf_counter()
    for i in range(10):
        view.frame(float(i), rgb, depth, depth, depth, depth, np.zeros((1, 2)), np.ones(1))
    returned_s = time.perf_counter() - t0
    assert view.dropped == 10 - IMAGE_SLOTS
    view.close()
    assert view.errors == 0
    got = entities(tmp_path / "v.rrd")
    assert got["/world/vehicle/camera/depth"][0] == IMAGE_SLOTS
    assert returned_s < 2.0  # none waited for the stuck logger
