"""The RealSense driver through pyrealsense2 itself: a software device and a recording."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2")

from drivers.realsense import RealSenseCamera  # noqa: E402
from tests.contract.rs_software import SERIAL, SoftwareD435i  # noqa: E402


def test_frames_from_a_software_device_come_through_aligned_and_stamped() -> None:
    dev = SoftwareD435i()

    async def main() -> list:
        cam = RealSenseCamera(320, 240, 60, serial=SERIAL, preset="high_accuracy", context=dev.ctx)
        await cam.start(timeout_s=5.0)
        assert cam.intrinsics.fx == pytest.approx(305.0) and cam.intrinsics.cy == pytest.approx(121.0)
        th = dev.feed(40)
        got, seq = [], 0
        t_end = time.monotonic() + 5.0
        while len(got) < 20 and time.monotonic() < t_end:
            f = await cam.wait_frame(seq, timeout_s=1.0)
            if f is None:
                continue
            seq = f.seq
            got.append((f, time.monotonic()))
        th.join()
        await cam.stop()
        return got

    got = asyncio.run(main())
    assert len(got) >= 15
    for f, t_recv in got:
        k = round(float(np.median(f.depth_m)) * 1000) - 1000  # depth 1000 + k mm
        assert f.depth_m.shape == (240, 320) and f.depth_m.dtype == np.float32
        assert f.rgb is not None and f.rgb.shape == (240, 320, 3)
        assert 1 <= k <= 40
        assert abs(int(f.rgb[120, 160, 0]) - k) <= 1  # colour and depth of the same frame (or its neighbour)
        assert f.t_s <= t_recv and t_recv - f.t_s < 0.5  # host monotonic time
        assert np.isfinite(f.device_t_s)
    seqs = [f.seq for f, _ in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_a_slow_consumer_gets_the_newest_frame_not_a_queue() -> None:
    dev = SoftwareD435i()

    async def main() -> tuple:
        cam = RealSenseCamera(320, 240, 60, serial=SERIAL, context=dev.ctx)
        await cam.start(timeout_s=5.0)
        th = dev.feed(30)
        th.join()
        await asyncio.sleep(0.3)
        f = cam.latest()
        await cam.stop()
        return f, cam.stats

    f, stats = asyncio.run(main())
    assert f is not None
    assert float(np.median(f.depth_m)) == pytest.approx(1.030, abs=0.0015)  # the last one (k = 30)
    assert stats.frames >= 25


def test_recording_plays_back_through_the_driver(tmp_path: Path) -> None:
    dev = SoftwareD435i()
    path = tmp_path / "rec.db3"
    rec = rs.recorder(str(path), dev.dev)
    rds, rcs = rec.query_sensors()
    rdp = next(p for p in rds.get_stream_profiles() if p.stream_type() == rs.stream.depth)
    rcp = next(p for p in rcs.get_stream_profiles() if p.stream_type() == rs.stream.color)
    q = rs.frame_queue(100)
    rds.open(rdp)
    rcs.open(rcp)
    rds.start(q)
    rcs.start(q)
    t0 = time.time() * 1000.0
    for k in range(1, 13):
        dev.inject_pair(k, t0 + k * 1000.0 / 60)
        time.sleep(1.0 / 60)  # recorded at the camera's pace
    time.sleep(0.2)
    while q.try_wait_for_frame(50)[0]:
        pass
    rds.stop()
    rcs.stop()
    rds.close()
    rcs.close()
    del rec, rds, rcs
    assert path.stat().st_size > 0

    async def main() -> list:
        # At the recorded pace, so the newest-only slot does not drop frames a fast reader would skip.
        cam = RealSenseCamera(320, 240, 60, playback_file=path, realtime_playback=True)
        await cam.start(timeout_s=5.0)
        frames, seq = [], 0
        while not cam.playback_finished.is_set() or cam.latest() is None or cam.latest().seq > seq:
            f = await cam.wait_frame(seq, timeout_s=0.5)
            if f is None:
                if cam.playback_finished.is_set():
                    break
                continue
            seq = f.seq
            frames.append(f)
        await cam.stop()
        # Real-time playback into a newest-only slot: a busy machine drops a few (8 of 12 seen
        # under a full test run); the content check below is what matters.
        assert cam.stats.frames >= 6
        return frames

    frames = asyncio.run(main())
    ks = sorted({round(float(np.median(f.depth_m)) * 1000) - 1000 for f in frames})
    assert len(ks) >= 6 and set(ks) <= set(range(1, 13))  # recorded frames, in order, none invented
    assert [round(float(np.median(f.depth_m)) * 1000) - 1000 for f in frames] == sorted(ks)
    assert all(f.intrinsics.fx == pytest.approx(305.0) for f in frames)  # the recorded intrinsics


def test_no_device_is_a_clear_error() -> None:
    async def main() -> None:
        cam = RealSenseCamera(320, 240, 60, serial="NOSUCHSERIAL", context=rs.context(), reconnect_s=0.1)
        await cam.start(timeout_s=0.5)

    from drivers.base import CameraError

    with pytest.raises(CameraError, match="no device or stream"):
        asyncio.run(main())
