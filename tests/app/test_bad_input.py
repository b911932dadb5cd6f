"""Bad input never crashes rnav and never flies: generated defects and property-based fuzzing.

Missions and settings go through the real loaders: every document is either accepted as a
valid, finite model or rejected with an :class:`InputError` that names the file, the field
and the reason; no other exception. MAVLink datagrams of any shape go into the mock
autopilot: it ignores what it cannot use and its vehicle state stays finite.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.core.yamlio import InputError, parse_yaml_text, validate_document
from app.mission import Mission, parse_mission
from app.settings import Settings
from app.verify.badinput import VALID_MISSION, VALID_SETTINGS, check_document, documents, mavlink_datagrams


@pytest.mark.parametrize("kind", ["mission", "settings"])
def test_every_generated_defect_is_rejected(kind: str) -> None:
    rng = np.random.default_rng(7)
    verdicts = {(b.category, check_document(b)) for b in documents(kind, rng, 80)}
    bad = [v for v in verdicts if v[1] != "rejected"]
    assert not bad, bad
    assert len({c for c, _ in verdicts}) >= 8  # the categories are all exercised


JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**12), 10**12)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=10), kids, max_size=4),
    max_leaves=12,
)


def _paths(doc: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out += _paths(v, (*prefix, i))
    return out


def _replace(doc: Any, path: tuple, value: Any) -> Any:
    if not path:
        return value
    doc = copy.deepcopy(doc)
    node = doc
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return doc


def _mutated(valid: dict[str, Any]) -> st.SearchStrategy[Any]:
    paths = _paths(valid)
    return st.tuples(st.sampled_from(paths), JSON).map(lambda pv: _replace(valid, pv[0], pv[1]))


def _yaml_bytes(doc: Any) -> bytes:
    return yaml.safe_dump(doc, allow_unicode=True).encode()


def _finite_numbers(obj: Any) -> bool:
    if isinstance(obj, float):
        return math.isfinite(obj)
    if isinstance(obj, dict):
        return all(_finite_numbers(v) for v in obj.values())
    if isinstance(obj, list | tuple):
        return all(_finite_numbers(v) for v in obj)
    return True


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_mutated(VALID_MISSION))
def test_mission_fuzz_is_accepted_valid_or_rejected_clearly(doc: Any) -> None:
    try:
        m = parse_mission(_yaml_bytes(doc), "fuzz.yaml")
    except InputError as e:
        assert e.errors and all(err.reason for err in e.errors)
        assert "fuzz.yaml" in str(e)
        return
    assert isinstance(m, Mission)
    assert _finite_numbers(m.model_dump()) and m.cruise_speed_m_s > 0 and m.waypoints


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_mutated(VALID_SETTINGS))
def test_settings_fuzz_is_accepted_valid_or_rejected_clearly(doc: Any) -> None:
    try:
        s = validate_document(
            Settings, parse_yaml_text(_yaml_bytes(doc), "fuzz.yaml", "settings"), "fuzz.yaml", "settings"
        )
    except InputError as e:
        assert e.errors and all(err.reason for err in e.errors)
        assert "fuzz.yaml" in str(e)
        return
    assert _finite_numbers(s.model_dump())


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=2048))
def test_arbitrary_bytes_as_a_mission_never_crash(data: bytes) -> None:
    try:
        parse_mission(data, "bytes.yaml")
    except InputError as e:
        assert e.errors and "bytes.yaml" in str(e)


@pytest.fixture(scope="module")
def px4():
    from app.fly import free_udp_port
    from app.settings import load_settings
    from sitl.mock_px4 import MockPx4
    from sitl.world import load_world

    p = MockPx4(
        load_settings("sim").sim_spec(), load_world("empty"), 0, target=f"127.0.0.1:{free_udp_port()}", listen_port=0
    )
    yield p
    p.conn.close()


def test_malformed_mavlink_never_crashes_the_mock_autopilot(px4) -> None:
    import socket

    rng = np.random.default_rng(3)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cats = set()
    try:
        for cat, data in mavlink_datagrams(rng, 400):
            cats.add(cat)
            sock.sendto(data, ("127.0.0.1", px4.listen_port))
            px4.step()
    finally:
        sock.close()
    assert np.all(np.isfinite(px4.sim.plant.x))
    assert px4.truth.malformed > 0  # the garbage was seen, counted and ignored
    assert len(cats) >= 5
