"""Bad inputs, generated: documents and MAVLink messages that must be rejected, never crash.

Every generated mission or settings document is invalid by construction (one defect from
each category below, applied to a valid document), so each must be rejected with an
:class:`app.core.yamlio.InputError` naming the field; anything else (accepted, or another
exception) is a finding. Categories: wrong type, NaN/inf, negative or absurd numbers, huge
lists, unknown keys, duplicate keys, alias bombs, unsafe tags, non-UTF-8, oversize, not a
mapping, missing required fields.

The MAVLink generator yields raw datagrams for ``rnav mock-px4``: truncated and corrupted
frames, and well-formed setpoints with NaN, inf and out-of-range values.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import yaml

from app.core.yamlio import MAX_FILE_BYTES, InputError

VALID_MISSION: dict[str, Any] = {
    "name": "bad-input",
    "takeoff_altitude_m": 1.5,
    "cruise_speed_m_s": 3.0,
    "waypoints": [{"north_m": 10.0, "east_m": 0.0, "down_m": -1.5}, {"north_m": 20.0, "east_m": 2.0, "down_m": -2.0}],
}
VALID_SETTINGS: dict[str, Any] = {
    "runtime": {"control_rate_hz": 200.0, "perception_hover_age_s": 0.25},
    "nmpc": {"horizon_steps": 10, "cbf_lambda": 3.0, "q_pos": [60.0, 60.0, 80.0], "adaptive_weights": True},
    "perception": {"max_points": 10, "depth_net": {"backend": "simulated"}},
    "vehicle": {"mass_kg": 1.2},
}

# Fields (dotted, with list indices) and values no schema may accept there.
_MISSION_NUMBERS = [
    "takeoff_altitude_m",
    "cruise_speed_m_s",
    "waypoints.0.north_m",
    "waypoints.1.down_m",
    "waypoints.0.east_m",
]
_SETTINGS_NUMBERS = [
    "runtime.control_rate_hz",
    "runtime.perception_hover_age_s",
    "nmpc.cbf_lambda",
    "nmpc.horizon_steps",
    "vehicle.mass_kg",
    "perception.max_points",
]
_WRONG_TYPES: list[Any] = ["fast", True, None, [1.0], {"a": 1}, "3"]
_NON_FINITE = [math.nan, math.inf, -math.inf]
_ABSURD = {
    "takeoff_altitude_m": [-5.0, 0.0, 1e5],
    "cruise_speed_m_s": [-3.0, 0.0, 1e4],
    "waypoints.0.north_m": [1e9, -1e12],
    "waypoints.1.down_m": [1e4, -1e6],
    "waypoints.0.east_m": [1e9],
    "runtime.control_rate_hz": [0.0, -200.0, 1e9],
    "runtime.perception_hover_age_s": [-1.0, 0.0],
    "nmpc.cbf_lambda": [0.0, -3.0],
    "nmpc.horizon_steps": [0, -10, 100000],
    "vehicle.mass_kg": [0.0, -1.2, 1e6],
    "perception.max_points": [-1, 100000],
}


@dataclass(frozen=True)
class BadInput:
    kind: str  # "mission" or "settings"
    category: str
    data: bytes


def _set(doc: Any, dotted: str, value: Any) -> Any:
    d = copy.deepcopy(doc)
    parts = dotted.split(".")
    cur = d
    for p in parts[:-1]:
        cur = cur[int(p)] if isinstance(cur, list) else cur[p]
    last = parts[-1]
    if isinstance(cur, list):
        cur[int(last)] = value
    else:
        cur[last] = value
    return d


def _dump(doc: Any) -> bytes:
    return yaml.safe_dump(doc, sort_keys=False, allow_unicode=True).encode()


class _Defects:
    """The single-defect documents of one ``kind`` (mission or settings): each method makes
    one, drawing what it changes from ``rng``."""

    def __init__(self, kind: str, rng: np.random.Generator) -> None:
        self.kind, self.rng = kind, rng
        self.valid = VALID_MISSION if kind == "mission" else VALID_SETTINGS
        self.numbers = _MISSION_NUMBERS if kind == "mission" else _SETTINGS_NUMBERS

    def wrong_type(self) -> BadInput:
        f = self.numbers[self.rng.integers(len(self.numbers))]
        v = _WRONG_TYPES[self.rng.integers(len(_WRONG_TYPES))]
        return BadInput(self.kind, "wrong_type", _dump(_set(self.valid, f, v)))

    def non_finite(self) -> BadInput:
        f = self.numbers[self.rng.integers(len(self.numbers))]
        v = _NON_FINITE[self.rng.integers(len(_NON_FINITE))]
        return BadInput(self.kind, "non_finite", _dump(_set(self.valid, f, v)))

    def absurd(self) -> BadInput:
        f = self.numbers[self.rng.integers(len(self.numbers))]
        vals = _ABSURD[f]
        return BadInput(self.kind, "absurd_number", _dump(_set(self.valid, f, vals[self.rng.integers(len(vals))])))

    def huge_list(self) -> BadInput:
        if self.kind == "mission":
            wp = [
                {"north_m": float(i % 50), "east_m": 0.0, "down_m": -1.5}
                for i in range(int(self.rng.integers(501, 3000)))
            ]
            return BadInput(self.kind, "huge_list", _dump({**self.valid, "waypoints": wp}))
        return BadInput(
            self.kind, "huge_list", _dump(_set(self.valid, "nmpc.q_pos", [1.0] * int(self.rng.integers(4, 5000))))
        )

    def unknown_key(self) -> BadInput:
        key = "cruise_sped_m_s" if self.rng.random() < 0.5 else f"x{self.rng.integers(1000)}"
        if self.kind == "mission":
            doc = (
                _set(self.valid, "waypoints.0", {**self.valid["waypoints"][0], key: 1.0})
                if self.rng.random() < 0.5
                else {**self.valid, key: 1}
            )
        else:
            doc = (
                _set(self.valid, "nmpc", {**self.valid["nmpc"], key: 1.0})
                if self.rng.random() < 0.5
                else {**self.valid, key: {}}
            )
        return BadInput(self.kind, "unknown_key", _dump(doc))

    def duplicate_key(self) -> BadInput:
        text = _dump(self.valid).decode()
        first = text.splitlines()[0]
        return BadInput(self.kind, "duplicate_key", (text + first + "\n").encode())

    def alias_bomb(self) -> BadInput:
        lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
        for i in range(1, int(self.rng.integers(6, 10))):
            refs = ", ".join([f"*a{i - 1}"] * 9)
            lines.append(f"a{i}: &a{i} [{refs}]")
        return BadInput(self.kind, "alias_bomb", ("\n".join(lines) + "\n").encode())

    def unsafe_tag(self) -> BadInput:
        tag = ["!!python/object/apply:os.system ['true']", "!!python/name:os.system", "!!binary aGVsbG8="][
            self.rng.integers(3)
        ]
        return BadInput(self.kind, "unsafe_tag", f"name: {tag}\n".encode())

    def non_utf8(self) -> BadInput:
        raw = _dump(self.valid)
        i = int(self.rng.integers(0, len(raw)))
        return BadInput(self.kind, "non_utf8", raw[:i] + b"\xff\xfe\xc3" + raw[i:])

    def oversize(self) -> BadInput:
        return BadInput(self.kind, "oversize", _dump(self.valid) + b"# " + b"x" * (MAX_FILE_BYTES + 10) + b"\n")

    def not_mapping(self) -> BadInput:
        body = [b"- 1\n- 2\n", b"just a string\n", b"42\n", b"[]\n"][self.rng.integers(4)]
        return BadInput(self.kind, "not_a_mapping", body)

    def missing(self) -> BadInput:
        if self.kind == "mission":
            doc = (
                {k: v for k, v in self.valid.items() if k != "waypoints"}
                if self.rng.random() < 0.5
                else {**self.valid, "waypoints": []}
            )
        else:
            doc = _set(self.valid, "perception.depth_net", {"backend": "tensorflow"})  # not one of the choices
        return BadInput(self.kind, "missing_or_invalid_choice", _dump(doc))

    def makers(self) -> list[Callable[[], BadInput]]:
        """One maker per category, in a fixed order."""
        return [
            self.wrong_type,
            self.non_finite,
            self.absurd,
            self.huge_list,
            self.unknown_key,
            self.duplicate_key,
            self.alias_bomb,
            self.unsafe_tag,
            self.non_utf8,
            self.oversize,
            self.not_mapping,
            self.missing,
        ]


def documents(kind: str, rng: np.random.Generator, n_random: int = 100) -> Iterator[BadInput]:
    """Every category once, then ``n_random`` random single-defect documents."""
    makers = _Defects(kind, rng).makers()
    for m in makers:
        yield m()
    for _ in range(n_random):
        yield makers[rng.integers(len(makers))]()


def check_document(bad: BadInput) -> str:
    """'rejected' (an InputError naming the field), 'accepted' (a finding) or 'crashed: ...'."""
    from app.core.yamlio import parse_yaml_text, validate_document
    from app.mission import parse_mission
    from app.settings import Settings

    try:
        if bad.kind == "mission":
            parse_mission(bad.data, "bad-input")
        else:
            validate_document(Settings, parse_yaml_text(bad.data, "bad-input", "settings"), "bad-input", "settings")
    except InputError as e:
        return "rejected" if e.errors and all(err.reason for err in e.errors) else "crashed: empty error"
    except Exception as e:  # anything but a clear InputError is a bug
        return f"crashed: {type(e).__name__}: {e}"
    return "accepted"


def mavlink_datagrams(rng: np.random.Generator, n: int = 300) -> Iterator[tuple[str, bytes]]:
    """(category, datagram) for the mock autopilot's MAVLink input."""
    from pymavlink.dialects.v20 import common as mavlink

    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    bad_floats = [math.nan, math.inf, -math.inf, 1e38, -1e38, 1e9]

    def pick() -> float:
        return float(bad_floats[rng.integers(len(bad_floats))]) if rng.random() < 0.7 else float(rng.normal(0, 1e3))

    def target() -> bytes:
        kind = int(rng.integers(3))
        if kind == 0:  # body rates + thrust
            m = mav.set_attitude_target_encode(
                0, 1, 1, 0b00000111 ^ 0b111, [1, 0, 0, 0], pick(), pick(), pick(), pick()
            )
        elif kind == 1:  # attitude quaternion out of range
            m = mav.set_attitude_target_encode(0, 1, 1, 0, [pick(), pick(), pick(), pick()], 0, 0, 0, pick())
        else:  # position / velocity
            m = mav.set_position_target_local_ned_encode(
                0, 1, 1, 1, 0, pick(), pick(), pick(), pick(), pick(), pick(), 0, 0, 0, pick(), 0
            )
        return bytes(m.pack(mav))

    def command() -> bytes:
        m = mav.command_long_encode(1, 1, int(rng.integers(0, 65536)), 0, *[pick() for _ in range(7)])
        return bytes(m.pack(mav))

    def actuator() -> bytes:
        m = mav.set_actuator_control_target_encode(0, 0, 1, 1, [pick() for _ in range(8)])
        return bytes(m.pack(mav))

    def truncated() -> bytes:
        full = target()
        return full[: int(rng.integers(1, len(full)))]

    def corrupted() -> bytes:
        full = bytearray(target())
        for _ in range(int(rng.integers(1, 6))):
            full[int(rng.integers(0, len(full)))] = int(rng.integers(0, 256))
        return bytes(full)

    def noise() -> bytes:
        return rng.integers(0, 256, int(rng.integers(1, 300))).astype(np.uint8).tobytes()

    makers = {
        "setpoint_out_of_range": target,
        "command_out_of_range": command,
        "actuators_out_of_range": actuator,
        "truncated": truncated,
        "corrupted": corrupted,
        "noise": noise,
    }
    names = list(makers)
    for i in range(n):
        name = names[i % len(names)] if i < len(names) else names[int(rng.integers(len(names)))]
        yield name, makers[name]()
