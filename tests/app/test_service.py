"""The companion-computer service: HTTP API, uploads, persistence, sd_notify, the systemd unit."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from app.service.api import Service, ServiceConfigError, check_service_settings, create_app, watchdog_loop
from app.service.sdnotify import Notifier
from app.service.store import Store
from app.settings import Settings
from drivers.clock import Clock
from tests.rerun_tools import Viewer, entities

REPO = Path(__file__).resolve().parents[2]
TOKEN = "0123456789abcdef-test-token"
GOOD = b"""name: hop
takeoff_altitude_m: 1.5
cruise_speed_m_s: 2.0
waypoints:
  - {north_m: 10.0, east_m: 0.0, down_m: -1.5}
"""


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture()
def api(tmp_path: Path) -> Iterator[tuple[TestClient, Store, Path]]:
    settings = Settings().with_overrides({"service": {"data_dir": str(tmp_path), "max_upload_bytes": 2048}})
    store = Store(tmp_path)
    service = Service(settings, store, Clock())
    with TestClient(create_app(service, TOKEN)) as client:
        client.headers["authorization"] = f"Bearer {TOKEN}"
        yield client, store, tmp_path


def test_upload_list_fetch(api) -> None:
    client, store, _ = api
    r = client.post("/missions", content=GOOD)
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    assert r.json() == {"id": mid, "name": "hop", "waypoints": 1}
    assert [m["id"] for m in client.get("/missions").json()] == [mid]
    got = client.get(f"/missions/{mid}").json()
    assert got["yaml"] == GOOD.decode() and got["mission"]["waypoints"][0]["north_m"] == 10.0
    assert store.mission(mid)[1] == GOOD  # byte for byte


BAD = [
    ("schema", b"name: x\nwaypoints: [{north_m: 1, east_m: 0, down_m: -1.5}]\ncruise_speed: 2\n", 422, "cruise_speed"),
    ("type", b"name: x\nwaypoints: [{north_m: far, east_m: 0, down_m: -1.5}]\n", 422, "waypoints.0.north_m"),
    ("malformed", b"name: x\nwaypoints: [{north_m: 1, east_m: 0\n", 400, ""),
    ("unsafe tag", b"name: !!python/object/apply:os.system ['true']\nwaypoints: []\n", 400, ""),
    ("duplicate key", b"name: a\nname: b\nwaypoints: [{north_m: 1, east_m: 0, down_m: -1.5}]\n", 400, ""),
    ("geofence", b"name: x\nwaypoints: [{north_m: 500, east_m: 0, down_m: -1.5}]\n", 422, "waypoints.0"),
    ("too high", b"name: x\nwaypoints: [{north_m: 5, east_m: 0, down_m: -80}]\n", 422, "waypoints.0.down_m"),
    ("oversize", b"name: x\n# " + b"z" * 4096 + b"\nwaypoints: []\n", 413, ""),
    ("not utf-8", b"name: \xff\xfe\nwaypoints: []\n", 400, ""),
]


@pytest.mark.parametrize(("what", "body", "code", "field"), BAD, ids=[b[0] for b in BAD])
def test_bad_uploads_are_rejected_whole(api, what: str, body: bytes, code: int, field: str) -> None:
    client, _, root = api
    client.post("/missions", content=GOOD)
    before = _snapshot(root)
    r = client.post("/missions", content=body)
    assert r.status_code == code, (what, r.text)
    detail = r.json()
    assert detail["error"]  # a message for the operator
    if field:
        assert field in [e["field"] for e in detail["errors"]], detail
        assert all(e["reason"] for e in detail["errors"])
    assert _snapshot(root) == before  # nothing changed on disk
    assert len(client.get("/missions").json()) == 1


def test_tokens(api) -> None:
    client, _, root = api
    before = _snapshot(root)
    for hdr in ({}, {"authorization": "Bearer wrong-token-wrong-token"}, {"authorization": TOKEN}):
        c = TestClient(client.app)
        r = c.post("/missions", content=GOOD, headers=hdr)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert c.get("/status", headers=hdr).status_code == 401
    assert _snapshot(root) == before
    assert client.get("/status").status_code == 200


def test_ids_never_reach_the_filesystem(api) -> None:
    client, _, root = api
    (root / "secret.json").write_text("{}")
    for bad in ("..%2Fsecret", "../secret", "secret", "0" * 11, "ZZZZZZZZZZZZ", "%2e%2e"):
        assert client.get(f"/missions/{bad}").status_code == 404
        assert client.get(f"/flights/{bad}").status_code == 404
        assert client.post(f"/missions/{bad}/start").status_code in (404, 409)


def test_start_needs_a_ready_service_and_openapi_describes_the_api(api) -> None:
    client, _, _ = api
    mid = client.post("/missions", content=GOOD).json()["id"]
    r = client.post(f"/missions/{mid}/start")
    assert r.status_code == 409 and "starting" in r.text  # the drivers never came up: nothing arms
    assert client.post("/abort").json() == {"aborted": False}
    paths = set(client.get("/openapi.json").json()["paths"])
    assert {"/missions", "/missions/{mission_id}", "/missions/{mission_id}/start", "/abort", "/status"} <= paths
    assert {"/flights", "/flights/{flight_id}"} <= paths


def test_binding_off_loopback_needs_a_token_or_mtls(tmp_path: Path) -> None:
    s = Settings().with_overrides({"service": {"bind_host": "0.0.0.0"}})
    with pytest.raises(ServiceConfigError, match="not loopback"):
        check_service_settings(s)
    assert check_service_settings(s.with_overrides({"service": {"token": TOKEN}})) == TOKEN
    tok = tmp_path / "tok"
    tok.write_text("short\n")
    with pytest.raises(ServiceConfigError, match="at least 16"):
        check_service_settings(s.with_overrides({"service": {"token_file": str(tok)}}))
    assert check_service_settings(Settings()) is None  # loopback: a token is optional


# --------------------------------------------------------------------------- sd_notify
class FakeNotifySocket:
    """A datagram socket standing in for systemd's $NOTIFY_SOCKET.

    ``reader=True`` drains it continuously from a thread, as systemd does; otherwise
    :meth:`drain` reads what is queued.
    """

    def __init__(self, path: Path, reader: bool = False) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.messages: list[str] = []
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        if reader:
            self.sock.settimeout(0.1)
            self._thread = threading.Thread(target=self._read, daemon=True)
            self._thread.start()
        else:
            self.sock.setblocking(False)

    def _read(self) -> None:
        while self.sock.fileno() >= 0:
            try:
                msg = self.sock.recv(4096).decode()
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                self.messages.append(msg)

    def drain(self) -> list[str]:
        if self._thread is None:
            while True:
                try:
                    self.messages.append(self.sock.recv(4096).decode())
                except BlockingIOError:
                    break
        with self._lock:
            return list(self.messages)

    def close(self) -> None:
        self.sock.close()
        if self._thread is not None:
            self._thread.join(1.0)


def test_notifier_speaks_sd_notify(tmp_path: Path) -> None:
    fake = FakeNotifySocket(tmp_path / "notify")
    n = Notifier({"NOTIFY_SOCKET": str(fake.path), "WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid())})
    assert n.enabled and n.watchdog_period_s == pytest.approx(2.5)
    assert n.ready("waiting") and n.watchdog() and n.stopping()
    assert fake.drain() == ["READY=1\nSTATUS=waiting", "WATCHDOG=1", "STOPPING=1"]
    fake.close()
    assert not n.watchdog()  # the socket went away: reported, not raised
    assert not Notifier({}).ready() and Notifier({}).watchdog_period_s is None
    assert Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "1"}).watchdog_period_s is None


def test_notifier_abstract_socket() -> None:
    name = f"rnav-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    try:
        assert Notifier({"NOTIFY_SOCKET": "@" + name}).ready()
        assert s.recv(100) == b"READY=1"
    finally:
        s.close()


@pytest.mark.realtime
def test_watchdog_pings_only_while_healthy(tmp_path: Path) -> None:
    fake = FakeNotifySocket(tmp_path / "notify")
    service = Service(Settings(), Store(tmp_path / "data"), Clock(), Notifier({"NOTIFY_SOCKET": str(fake.path)}))
    health = {"ok": True}
    service.healthy = lambda: health["ok"]  # type: ignore[method-assign]

    async def scenario() -> tuple[int, int]:
        task = asyncio.create_task(watchdog_loop(service, 0.02))
        await asyncio.sleep(0.21)
        n_healthy = len(fake.drain())
        health["ok"] = False  # e.g. the control loop stopped in flight
        await asyncio.sleep(0.21)
        n_after = len(fake.drain())
        task.cancel()
        return n_healthy, n_after

    n_healthy, n_after = asyncio.run(scenario())
    assert n_healthy >= 5 and all(m == "WATCHDOG=1" for m in fake.messages)
    assert n_after == n_healthy  # no ping at all while unhealthy: systemd restarts rnav
    fake.close()


def test_service_health_follows_the_control_loop(tmp_path: Path) -> None:
    async def scenario() -> None:
        clock = Clock()
        service = Service(Settings(), Store(tmp_path), clock)
        assert not service.healthy()  # starting: no drivers

        class FakeFc:
            connected = True

            def status(self):
                return self

        class FakeRuntime:
            last_control_t: float | None = None

        service.fc = FakeFc()  # type: ignore[assignment]
        service.state = "ready"
        assert service.healthy()
        FakeFc.connected = False
        assert not service.healthy()  # the autopilot link is down
        FakeFc.connected = True
        service.state, service.runtime = "flying", FakeRuntime()  # type: ignore[assignment]
        service.runtime.last_control_t = clock.now()  # type: ignore[union-attr]
        assert service.healthy()
        service.runtime.last_control_t = clock.now() - 1.0  # type: ignore[union-attr]
        assert not service.healthy()

    asyncio.run(scenario())


# --------------------------------------------------------------------------- systemd unit
@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_unit_file_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    def verify(text: str) -> subprocess.CompletedProcess[str]:
        unit = tmp_path / "rnav.service"
        unit.write_text(text)
        return subprocess.run(
            ["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60, check=False
        )

    text = (REPO / "systemd" / "rnav.service").read_text()
    assert "Type=notify" in text and "WatchdogSec=" in text and "Restart=on-failure" in text
    # The installed ExecStart (/opt/rnav/.venv/bin/rnav) does not exist here: point it at a binary that does.
    lines = [("ExecStart=/bin/true" if ln.startswith("ExecStart=") else ln) for ln in text.splitlines()]
    r = verify("\n".join(lines) + "\n")
    out = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    assert r.returncode == 0 and out == [], out
    # The check can fail: a misspelt setting is reported.
    r = verify("\n".join(lines).replace("Type=notify", "Type=notifyy") + "\n")
    assert "notifyy" in r.stdout + r.stderr


def test_install_script_is_valid_bash() -> None:
    subprocess.run(["bash", "-n", str(REPO / "systemd" / "install.sh")], check=True)


# --------------------------------------------------------------------------- end to end
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start(cfg: Path, port: int, notify: Path, log: Path) -> subprocess.Popen[bytes]:
    env = dict(os.environ, NOTIFY_SOCKET=str(notify), WATCHDOG_USEC="1000000", PYTHONUNBUFFERED="1")
    env.pop("WATCHDOG_PID", None)
    return subprocess.Popen(
        [sys.executable, "-m", "app", "serve", "--config", str(cfg), "--port", str(port)],
        cwd=REPO,
        env=env,
        stdout=log.open("ab"),
        stderr=subprocess.STDOUT,
    )


def _wait_ready(client: httpx.Client, proc: subprocess.Popen[bytes], log: Path, timeout_s: float = 120.0) -> dict:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        assert proc.poll() is None, log.read_text()[-3000:]
        try:
            st = client.get("/status").json()
            if st["service"] == "ready":
                return st
        except httpx.TransportError:
            pass
        time.sleep(0.25)
    raise AssertionError("service not ready: " + log.read_text()[-3000:])


def _poll(client: httpx.Client, cond, timeout_s: float) -> dict:
    t_end = time.monotonic() + timeout_s
    st: dict = {}
    while time.monotonic() < t_end:
        st = client.get("/status").json()
        if cond(st):
            return st
        time.sleep(0.1)
    raise AssertionError(f"condition not met within {timeout_s} s: {st}")


def _stop(proc: subprocess.Popen[bytes]) -> int:
    proc.send_signal(signal.SIGTERM)
    return proc.wait(30)


@pytest.fixture
def operator(tmp_path: Path) -> Iterator[Viewer]:
    """The operator's rerun viewer, listening (stopped after the test in any case)."""
    with Viewer(tmp_path / "operator.rrd") as v:
        yield v


@pytest.mark.realtime
@pytest.mark.slow
def test_serve_end_to_end_with_the_mock_autopilot_and_camera(tmp_path: Path, operator: Viewer) -> None:
    """rnav serve: ready, upload over HTTP, start, watch it land, fetch the record; restart keeps the missions."""
    data = tmp_path / "data"
    cfg = tmp_path / "serve.yaml"
    # The operator's rerun viewer (viz.rerun): the flights stream to it as they fly.
    cfg.write_text(
        "drivers: {flight_controller: mock, camera: mock}\n"
        "perception: {depth_net: {backend: simulated}}\n"
        f"service: {{token: {TOKEN}, data_dir: '{data}', sim_world: poles, geofence: {{max_distance_m: 40}}}}\n"
        f"viz: {{rerun: '{operator.address}', frame_hz: 2}}\n"
    )
    port = _free_port()
    fake = FakeNotifySocket(tmp_path / "notify", reader=True)
    log = tmp_path / "serve.log"
    proc = _start(cfg, port, fake.path, log)
    headers = {"authorization": f"Bearer {TOKEN}"}
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=headers, timeout=10.0) as client:
            st = _wait_ready(client, proc, log)
            assert st["vehicle"]["armed"] is False  # ready, and it never armed by itself
            assert any(m.startswith("READY=1") for m in fake.drain())
            mission = tmp_path / "short.yaml"
            mission.write_text(
                "name: short\ntakeoff_altitude_m: 1.5\ncruise_speed_m_s: 3.0\n"
                "waypoints: [{north_m: 14.0, east_m: 0.0, down_m: -1.5}]\n"
            )
            up = subprocess.run(
                [sys.executable, "-m", "app", "mission", "upload", str(mission), "--to", f"http://127.0.0.1:{port}"],
                cwd=REPO,
                env=dict(os.environ, RNAV_TOKEN=TOKEN),
                capture_output=True,
                text=True,
                timeout=60,
                check=False,
            )
            assert up.returncode == 0, up.stderr
            mid = up.stdout.split(" as mission ")[1].split()[0]
            # A bad upload over real HTTP changes nothing.
            bad = client.post("/missions", content=b"name: far\nwaypoints: [{north_m: 90, east_m: 0, down_m: -1.5}]\n")
            assert bad.status_code == 422 and bad.json()["errors"][0]["field"] == "waypoints.0"
            assert [m["id"] for m in client.get("/missions").json()] == [mid]

            r = client.post(f"/missions/{mid}/start")
            assert r.status_code == 202, r.text
            fid = r.json()["flight_id"]
            assert client.post(f"/missions/{mid}/start").status_code == 409  # one mission at a time
            seen: set[str] = set()
            t_end = time.monotonic() + 150
            st = {}
            while time.monotonic() < t_end:
                st = client.get("/status").json()
                if "mission" in st:
                    seen.add(st["mission"]["state"])
                if st["service"] == "ready" and st.get("last_flight"):
                    break
                time.sleep(0.3)
            assert st["last_flight"]["id"] == fid and st["last_flight"]["state"] == "done", st
            assert {"flying", "landing"} & seen
            assert st["vehicle"]["armed"] is False and st["vehicle"]["in_air"] is False
            flights = client.get("/flights").json()
            assert [f["id"] for f in flights] == [fid]
            rec = client.get(f"/flights/{fid}").json()
            summary = rec["summary"]
            assert summary["reached_goal"] and not summary["collided"], summary
            assert summary["mission_id"] == mid
            assert {"record.json", "flight.csv", "summary.json", "report.png"} <= set(rec["files"])
            assert rec["record"]["meta"]["mission_doc"]["name"] == "short"
            png = client.get(f"/flights/{fid}/report.png")
            assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
            msgs = fake.drain()
            assert msgs.count("WATCHDOG=1") >= 5  # fed while healthy, through the flight

            # Abort in flight: offboard stops (the autopilot holds), then it lands (service.abort_action).
            back = client.post(
                "/missions",
                content=b"name: back\ncruise_speed_m_s: 1.0\nwaypoints: [{north_m: 0, east_m: 0, down_m: -1.5}]\n",
            )
            assert back.status_code == 201
            fid2 = client.post(f"/missions/{back.json()['id']}/start").json()["flight_id"]
            _poll(client, lambda st: st.get("mission", {}).get("state") == "flying", 60)
            time.sleep(1.0)
            assert client.post("/abort").json() == {"aborted": True}
            # Ready while the autopilot lands, or (a slow machine's polls miss that window: the
            # mock, like PX4, leaves LAND for HOLD after the disarm) already down.
            st = _poll(
                client,
                lambda st: st["service"] == "ready" and (st["vehicle"]["mode"] == "land" or not st["vehicle"]["armed"]),
                10,
            )
            assert st["last_flight"] == {"id": fid2, "state": "aborted", "reason": "aborted"}
            st = _poll(client, lambda st: not st["vehicle"]["armed"] and not st["vehicle"]["in_air"], 30)
            rec2 = client.get(f"/flights/{fid2}").json()
            assert rec2["summary"]["mission_state"] == "aborted" and not rec2["summary"]["collided"]
            events = rec2["record"]["events"]
            kinds = [e["kind"] for e in events]
            assert "safe_exit" in kinds and "abort" in kinds
            # The abort handed the vehicle to the autopilot's landing (service.abort_action).
            assert any(e["kind"] == "abort" and "land" in e["detail"] for e in events), events
            assert client.post("/abort").json() == {"aborted": False}  # nothing left to abort
        assert _stop(proc) == 0
        assert "STOPPING=1" in fake.drain()

        # Restart: the stored mission and the flight record are still there.
        proc = _start(cfg, port, fake.path, log)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=headers, timeout=10.0) as client:
            _wait_ready(client, proc, log)
            assert [m["id"] for m in client.get("/missions").json()] == [mid, back.json()["id"]]
            assert [f["id"] for f in client.get("/flights").json()] == [fid, fid2]
        assert _stop(proc) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        fake.close()
    # Both flights streamed to the operator's viewer as they flew (images decimated to 2 Hz).
    operator.stop()
    seen = entities(operator.path)
    for path in ("/world/vehicle", "/world/vehicle/camera/rgb", "/world/risk_memory", "/plots/nu", "/events"):
        assert path in seen, path
    # `rnav report` renders the stored record like `rnav sim` does.
    folder = data / "flights" / fid
    (folder / "report.png").unlink()
    subprocess.run([sys.executable, "-m", "app", "report", str(folder)], cwd=REPO, check=True, timeout=120)
    assert (folder / "report.png").exists()
    assert json.loads((folder / "summary.json").read_text())["flight_id"] == fid


@pytest.mark.timeout(60)  # a blocking send would hang here for good
def test_notify_never_blocks_when_nobody_reads(tmp_path: Path) -> None:
    fake = FakeNotifySocket(tmp_path / "notify")  # never drained
    n = Notifier({"NOTIFY_SOCKET": str(fake.path)})
    sent = [n.watchdog() for _ in range(5000)]
    assert sent[0] and not all(sent)  # the queue filled up; later messages were dropped, not waited for
    fake.close()
