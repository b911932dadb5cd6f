"""Stored missions and flight records of the service, on disk, written atomically.

Layout under ``data_dir``: ``missions/<id>.yaml`` (the uploaded text, as uploaded) with
``missions/<id>.json`` (name, upload time, size), and ``flights/<id>/`` (a flight record
folder: summary.json, record.json, flight.csv, report.png). Ids are generated here (12 hex
digits); a client's string never becomes a path: every id is checked against that pattern.
"""

from __future__ import annotations

import hashlib
import json
import re
import secrets
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.mission import Mission, parse_mission
from app.records.record import write_atomic

ID_RE = re.compile(r"^[0-9a-f]{12}$")


class UnknownId(KeyError):
    """No mission or flight with that id (or not an id at all)."""


@dataclass(frozen=True)
class StoredMission:
    id: str
    name: str
    uploaded_unix_s: float
    sha256: str
    size_bytes: int
    waypoints: int

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


class Store:
    """Missions and flights under ``root`` (created if needed)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root).expanduser()
        self.missions_dir = self.root / "missions"
        self.flights_dir = self.root / "flights"
        self.missions_dir.mkdir(parents=True, exist_ok=True)
        self.flights_dir.mkdir(parents=True, exist_ok=True)

    @staticmethod
    def check_id(mission_or_flight_id: str) -> str:
        if not ID_RE.match(mission_or_flight_id):
            raise UnknownId(mission_or_flight_id)
        return mission_or_flight_id

    def add_mission(self, text: bytes, mission: Mission) -> StoredMission:
        """Store a validated mission; the text is kept byte for byte."""
        mid = secrets.token_hex(6)
        meta = StoredMission(
            mid, mission.name, time.time(), hashlib.sha256(text).hexdigest(), len(text), len(mission.waypoints)
        )
        write_atomic(self.missions_dir / f"{mid}.yaml", text)
        write_atomic(self.missions_dir / f"{mid}.json", json.dumps(meta.as_dict()))
        return meta

    def missions(self) -> list[StoredMission]:
        out = []
        for p in sorted(self.missions_dir.glob("*.json")):
            try:
                out.append(StoredMission(**json.loads(p.read_text())))
            except (OSError, ValueError, TypeError):
                continue  # a half-written or foreign file is not a mission
        return sorted(out, key=lambda m: m.uploaded_unix_s)

    def mission(self, mid: str) -> tuple[StoredMission, bytes, Mission]:
        self.check_id(mid)
        meta_p, text_p = self.missions_dir / f"{mid}.json", self.missions_dir / f"{mid}.yaml"
        if not meta_p.exists() or not text_p.exists():
            raise UnknownId(mid)
        text = text_p.read_bytes()
        return StoredMission(**json.loads(meta_p.read_text())), text, parse_mission(text, f"mission {mid}")

    def new_flight(self) -> tuple[str, Path]:
        fid = secrets.token_hex(6)
        folder = self.flights_dir / fid
        folder.mkdir(parents=True)
        return fid, folder

    def flights(self) -> list[dict[str, Any]]:
        out = []
        for d in sorted(self.flights_dir.iterdir()):
            s = d / "summary.json"
            if ID_RE.match(d.name) and s.exists():
                try:
                    summary = json.loads(s.read_text())
                except ValueError:
                    continue
                out.append(
                    {
                        "id": d.name,
                        "mission": summary.get("mission"),
                        "state": summary.get("mission_state"),
                        "reached_goal": summary.get("reached_goal"),
                        "flight_time_s": summary.get("flight_time_s"),
                        "modified_unix_s": s.stat().st_mtime,
                    }
                )
        return sorted(out, key=lambda f: f["modified_unix_s"])

    def flight(self, fid: str) -> dict[str, Any]:
        self.check_id(fid)
        d = self.flights_dir / fid
        if not (d / "summary.json").exists():
            raise UnknownId(fid)
        record = json.loads((d / "record.json").read_text()) if (d / "record.json").exists() else {}
        return {
            "id": fid,
            "summary": json.loads((d / "summary.json").read_text()),
            "record": record,
            "files": sorted(p.name for p in d.iterdir()),
        }

    def flight_file(self, fid: str, name: str) -> Path:
        self.check_id(fid)
        if name not in ("flight.csv", "report.png", "record.json", "summary.json"):
            raise UnknownId(name)
        p = self.flights_dir / fid / name
        if not p.exists():
            raise UnknownId(name)
        return p
