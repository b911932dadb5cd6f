"""``rnav bench sim``: the table and JSON of the lock-step speed, and its determinism check."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from app.verify.bench import sim_speed


def _fake(digests: list[str]) -> Any:
    calls = iter(digests)

    def fly_once(world: str, speed_m_s: float | None = None, seed: int = 0) -> dict[str, Any]:
        d = next(calls)
        return {
            "sim_s": 18.0,
            "wall_s": 3.6 if d != "slow" else 9.0,
            "wall_over_sim": 0.2 if d != "slow" else 0.5,
            "cpu_over_sim": 0.3,
            "reached_goal": True,
            "collided": False,
            "frames_rendered": 1080,
            "digest": "x" if d == "slow" else d,
        }

    return fly_once


def test_the_speed_table_has_median_and_range_per_world(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # warm-up, then three flights of each world
    monkeypatch.setattr(sim_speed, "fly_once", _fake(["w", "x", "slow", "x", "y", "y", "y"]))
    out = sim_speed.run(str(tmp_path / "s.json"), worlds=("forest", "poles"), repeats=3)
    f = out["worlds"]["forest"]
    assert f["wall_over_sim_median"] == pytest.approx(0.2)
    assert f["wall_over_sim_max"] == pytest.approx(0.5)
    assert json.loads((tmp_path / "s.json").read_text())["worlds"]["poles"]["digest"] == "y"


def test_two_different_flights_of_one_seed_are_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sim_speed, "fly_once", _fake(["w", "x", "z"]))
    with pytest.raises(sim_speed.NotDeterministic, match=r"forest: 2 different flight\.csv"):
        sim_speed.run(None, worlds=("forest",), repeats=2)


def test_an_unknown_world_is_refused_before_anything_flies(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sim_speed, "fly_once", _fake([]))
    with pytest.raises(SystemExit, match="mars: not a shipped world"):
        sim_speed.run(None, worlds=("forest", "mars"))
    assert "forest" in sim_speed.SHIPPED_WORLDS and "swinging" in sim_speed.SHIPPED_WORLDS
