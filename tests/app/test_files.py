"""Settings, mission and world files: bad files are rejected with the file, the field and the reason."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.core.yamlio import InputError, parse_yaml_text
from app.mission import load_mission, parse_mission
from app.settings import Settings, load_settings
from sitl.world import load_world_file

GOOD_MISSION = """
name: t
takeoff_altitude_m: 1.5
cruise_speed_m_s: 3
waypoints:
  - {north_m: 10, east_m: 0, down_m: -1.5}
"""


def _write(tmp_path: Path, name: str, text: str | bytes) -> Path:
    p = tmp_path / name
    p.write_bytes(text.encode() if isinstance(text, str) else text)
    return p


def _fields(err: InputError) -> list[str]:
    return [e.field for e in err.errors]


def test_shipped_files_load() -> None:
    for profile in ("sim", "default", "jetson"):
        assert isinstance(load_settings(profile), Settings)
    m = load_mission("default")
    assert m.cruise_speed_m_s == 3.0 and m.path_m()[-1].tolist() == [30.0, 0.0, -1.5]


@pytest.mark.parametrize(
    ("text", "field", "reason"),
    [
        ("nmpc: {horizon_stepz: 10}", "nmpc.horizon_stepz", "unknown key"),
        ("nmpc: {horizon_steps: ten}", "nmpc.horizon_steps", "integer"),
        ("nmpc: {horizon_steps: 1}", "nmpc.horizon_steps", "greater than or equal to 2"),
        ("perception: {completion: {space: log}}", "perception.completion.space", "'depth' or 'disparity'"),
        ("vehicle: {mass_kg: .nan}", "vehicle.mass_kg", "finite"),
        ("drivers: {camera: kinect}", "drivers.camera", "'mock' or 'realsense'"),
    ],
)
def test_bad_settings_name_the_field(tmp_path: Path, text: str, field: str, reason: str) -> None:
    p = _write(tmp_path, "s.yaml", text)
    with pytest.raises(InputError) as ei:
        load_settings(p)
    err = ei.value
    assert err.source == str(p) and err.kind == "settings"
    assert field in _fields(err)
    assert reason in str(err)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        (GOOD_MISSION.replace("cruise_speed_m_s: 3", "cruise_speed_m_s: -3"), "cruise_speed_m_s"),
        (GOOD_MISSION.replace("cruise_speed_m_s: 3", "cruise_speed_m_s: 300"), "cruise_speed_m_s"),
        (GOOD_MISSION.replace("north_m: 10", "north_m: banana"), "waypoints.0.north_m"),
        (GOOD_MISSION + "colour: red\n", "colour"),
        (GOOD_MISSION.replace("  - {north_m: 10, east_m: 0, down_m: -1.5}", ""), "waypoints"),
        (GOOD_MISSION + "end: crash\n", "end"),
        (GOOD_MISSION.replace("down_m: -1.5", "down_m: -1e6"), "waypoints.0.down_m"),
    ],
)
def test_bad_missions_name_the_field(tmp_path: Path, text: str, field: str) -> None:
    with pytest.raises(InputError) as ei:
        load_mission(_write(tmp_path, "m.yaml", text))
    assert field in _fields(ei.value), ei.value


def test_geofence_rejects_waypoints_outside(tmp_path: Path) -> None:
    text = GOOD_MISSION + "geofence: {max_distance_m: 5, max_altitude_m: 3}\n"
    with pytest.raises(InputError) as ei:
        load_mission(_write(tmp_path, "m.yaml", text))
    assert "waypoints.0" in str(ei.value) and "geofence" in str(ei.value)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        (
            "obstacles: [{type: cylinder, north_m: 1, east_m: 0, radius_m: -1, height_m: 2}]",
            "obstacles.0.cylinder.radius_m",
        ),
        ("obstacles: [{type: blob, north_m: 1}]", "obstacles.0"),
        ("obstacles: [{type: box, north_m: 1, east_m: 0, down_m: -1, size_m: [1, 0, 1]}]", "obstacles.0.box"),
        (
            "obstacles: [{type: forest, density_per_m2: 0.1, region: {north_m: [5, 1], east_m: [0, 1]}}]",
            "obstacles.0.forest.region",
        ),
        (
            "obstacles: [{type: sphere, north_m: 1, east_m: 0, down_m: -1, radius_m: 1, extra: 2}]",
            "obstacles.0.sphere.extra",
        ),
    ],
)
def test_bad_worlds_name_the_field(tmp_path: Path, text: str, field: str) -> None:
    with pytest.raises(InputError) as ei:
        load_world_file(_write(tmp_path, "w.yaml", text))
    assert any(f.startswith(field) for f in _fields(ei.value)), ei.value


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"a: 1\na: 2\n", "duplicate key"),
        (b"\xff\xfe not utf8", "not UTF-8"),
        (b"a: [1, 2\n", "not valid YAML"),
        (b"x" * (1 << 20 + 1), "larger than"),
        (b"a: !!python/object/apply:os.system ['true']\n", "not valid YAML"),
        (b"- 1\n- 2\n", "mapping"),
    ],
)
def test_malformed_documents(data: bytes, reason: str) -> None:
    with pytest.raises(InputError) as ei:
        parse_mission(data, "upload")
    assert reason in str(ei.value)


def test_alias_bomb_is_refused() -> None:
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n"
    for k in "bcdefghij":
        prev = chr(ord(k) - 1)
        bomb += f"{k}: &{k} [*{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}]\n"
    with pytest.raises(InputError, match="aliases"):
        parse_yaml_text(bomb, "bomb", "mission")


def test_missing_file_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot read"):
        load_mission(tmp_path / "nope.yaml")
