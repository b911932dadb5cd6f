"""The lock-step speed-ups (#18) against what they replaced, result for result: the risk
memory's incremental cell table against the dict of cells (the same rows in the same order:
the ranking's stable sort breaks ties by it; the same track velocities and transient flags;
tracks forgotten with their last cell), the compiled single-linkage clusters against their
numpy formulation, label for label, ``RiskPoint.with_moved`` against
``dataclasses.replace``, the selector's vectorised border test against its loop, and the
memory's compiled ranking of static points against its numpy formulation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from app.core.geometry import R_BODY_CAM_FORWARD
from app.core.perception.cells import CellTable
from app.core.perception.tracks import clusters
from app.core.perception.ttc import RiskMemory, RiskSelector, closing_ttc
from app.core.types import CameraExtrinsics, CameraIntrinsics, RiskPoint
from app.settings import Settings


class _DictModel:
    """The storage RiskMemory had before #18: a dict of cells in insertion order."""

    def __init__(self) -> None:
        self.cells: dict[tuple[int, int, int], tuple[float, np.ndarray, tuple[str, int] | None, bool]] = {}
        self.track_cells: dict[tuple[str, int], set[tuple[int, int, int]]] = {}
        self.v: dict[tuple[str, int], np.ndarray] = {}
        self.moved: set[tuple[str, int]] = set()

    def drop(self, tk: tuple[str, int], key: tuple[int, int, int]) -> None:
        self.track_cells[tk].discard(key)
        if not self.track_cells[tk]:
            del self.track_cells[tk]
            self.v.pop(tk, None)
            self.moved.discard(tk)

    def put(self, key, t, p, sn, tk) -> None:  # type: ignore[no-untyped-def]
        old = self.cells.get(key)
        if old is not None and old[2] is not None and old[2] != tk:
            self.drop(old[2], key)
        self.cells[key] = (t, p, tk, sn)
        if tk is not None:
            self.track_cells.setdefault(tk, set()).add(key)

    def set_track(self, tk, v, moved) -> None:  # type: ignore[no-untyped-def]
        self.v[tk] = v
        if moved:
            self.moved.add(tk)

    def keep(self, keep: np.ndarray) -> None:
        for k, kept in zip(list(self.cells), keep, strict=True):
            if not kept:
                tk = self.cells.pop(k)[2]
                if tk is not None:
                    self.drop(tk, k)

    def arrays(self):  # type: ignore[no-untyped-def]
        cells = list(self.cells.values())
        V = np.array([self.v.get(c[2], np.zeros(3)) if c[2] is not None else np.zeros(3) for c in cells])
        M = np.array([c[2] is not None and c[2] in self.moved for c in cells], dtype=bool)
        return (
            np.array([c[0] for c in cells]),
            np.array([c[1] for c in cells]).reshape(-1, 3),
            V.reshape(-1, 3),
            M,
            np.array([c[3] for c in cells], dtype=bool),
        )


def test_cell_table_keeps_the_rows_and_tracks_of_the_dict_it_replaced(rng: np.random.Generator) -> None:
    table, model = CellTable(capacity=4), _DictModel()
    for step in range(3000):
        r = rng.random()
        if r < 0.7:  # a point into one of 64 cells, of one of 8 tracks or none
            i, j, k = (int(x) for x in rng.integers(0, 4, 3))
            key = (i, j, k)
            tk = None if rng.random() < 0.4 else ("raw", int(rng.integers(0, 8)))
            p, sn = rng.normal(size=3), bool(rng.random() < 0.5)
            table.put(key, float(step), p, sn, tk)
            model.put(key, float(step), p, sn, tk)
        elif r < 0.85:  # a track's velocity, for a track with cells
            tk = ("raw", int(rng.integers(0, 8)))
            assert table.has_track(tk) == (tk in model.track_cells)
            if table.has_track(tk):
                v = rng.normal(size=3) if rng.random() < 0.5 else np.zeros(3)
                table.set_track(tk, v, bool(v.any()))
                model.set_track(tk, v, bool(v.any()))
        else:  # forget some rows
            keep = rng.random(len(table)) < 0.8
            table.keep(keep)
            model.keep(keep)
        assert len(table) == len(model.cells)
        if step % 7 == 0:
            for a, b in zip(table.arrays(), model.arrays(), strict=True):
                np.testing.assert_array_equal(a, b)
            assert table.any_velocity == bool(model.arrays()[2].any())
            assert table.any_transient == bool(model.arrays()[3].any())
    assert set(table._track_slot) == set(model.track_cells)  # forgotten with their last cell


def _clusters_numpy(points_m: np.ndarray, link_m: float) -> np.ndarray:
    """The numpy formulation the kernel replaced (union-find over the pair matrix)."""
    n = len(points_m)
    parent = np.arange(n)

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = int(parent[i])
        return i

    if n > 1:
        d2 = ((points_m[:, None, :] - points_m[None, :, :]) ** 2).sum(axis=2)
        for i, j in zip(*np.nonzero(np.triu(d2 < link_m * link_m, 1)), strict=True):
            ri, rj = root(int(i)), root(int(j))
            if ri != rj:
                parent[max(ri, rj)] = min(ri, rj)
    roots = np.array([root(i) for i in range(n)], dtype=int)
    return np.unique(roots, return_inverse=True)[1].astype(int)


def test_compiled_clusters_give_the_numpy_formulations_labels(rng: np.random.Generator) -> None:
    for _ in range(500):
        n = int(rng.integers(0, 40))
        pts = rng.uniform(-2, 2, (n, 3)) * rng.uniform(0.1, 1.0)
        np.testing.assert_array_equal(clusters(pts, 0.6), _clusters_numpy(pts, 0.6))


def test_with_moved_is_replace() -> None:
    p = RiskPoint(np.array([1.0, 2.0, 3.0]), 0.7, (4, 5), 3.2, -1, True, False, True, True)
    q, r = p.with_moved(1), dataclasses.replace(p, moved=1)
    for f in dataclasses.fields(RiskPoint):  # every field, also one added later
        assert getattr(q, f.name) is getattr(r, f.name) or getattr(q, f.name) == getattr(r, f.name), f.name
    assert q.moved == 1 and p.moved == -1


def _cut_off_loop(sel: RiskSelector, uk, vk, dk, depth_m):  # type: ignore[no-untyped-def]
    """The per-cell loop RiskSelector._cut_off was before #18."""
    i, P = sel.intr, sel.cfg.pool_size_px
    out = np.zeros(len(uk), dtype=bool)
    for n in np.flatnonzero((uk < P) | (uk >= i.width - P)):
        col = 0 if uk[n] < P else i.width - 1
        r0 = (int(vk[n]) // P) * P
        border = depth_m[r0 : min(r0 + P, i.height), col]
        out[n] = bool((border <= dk[n] * 1.15 + 0.3).any())
    return out


def test_vectorised_border_test_is_the_loop(rng: np.random.Generator) -> None:
    intr = CameraIntrinsics(322, 238, 300.0, 300.0, 160.5, 118.5)  # partial cells at both borders
    sel = RiskSelector(intr, CameraExtrinsics(R_BODY_CAM_FORWARD, np.zeros(3)), Settings().perception_config().selector)
    seen = set()
    for _ in range(200):
        shape = (intr.height, intr.width)  # a far background, a few near pixels
        depth = np.where(rng.random(shape) < 0.03, rng.uniform(0.5, 3.0, shape), 9.0).astype(np.float32)
        n = int(rng.integers(0, 60))
        uk = np.concatenate([rng.integers(0, 12, n), rng.integers(intr.width - 12, intr.width, n)])
        vk = rng.integers(0, intr.height, 2 * n)
        dk = rng.uniform(0.3, 4.0, 2 * n)
        got = sel._cut_off(uk, vk, dk, depth)
        np.testing.assert_array_equal(got, _cut_off_loop(sel, uk, vk, dk, depth))
        seen |= set(got.tolist())
    assert seen == {True, False}


def _current_numpy(T, P, S, t_s, p, v, mem: RiskMemory):  # type: ignore[no-untyped-def]
    """RiskMemory.current's numpy formulation for static points (before #18's kernels)."""
    age = t_s - T
    d = P - p
    dist = np.sqrt((d * d).sum(axis=1))
    keep = (age <= mem.memory_s) | (dist <= mem.keep_near_m)
    P, d, dist, S = P[keep], d[keep], dist[keep], S[keep]
    closing, ttc = closing_ttc(d, dist, v)
    score = (dist - mem.r_safe_m) / np.maximum(closing, mem.v_floor_m_s)
    chosen = np.argsort(score, kind="stable")[: mem.max_points]
    return P[chosen], S[chosen], float(ttc[chosen].min()) if len(chosen) else math.inf, keep


def test_static_current_is_its_numpy_formulation(rng: np.random.Generator) -> None:
    for trial in range(200):
        mem = RiskMemory(memory_s=1.0, max_points=int(rng.integers(1, 12)), r_safe_m=0.5, keep_near_m=1.0)
        for f in range(int(rng.integers(1, 30))):
            # Coarse coordinates: equal scores (ties) and points exactly at the vehicle happen.
            pts = [
                RiskPoint(np.round(rng.uniform([-3, -3, -2], [8, 3, 0]), 0 if trial % 3 == 0 else 3), 1.0, (0, 0), 1.0,
                          sensed=bool(rng.random() < 0.5))
                for _ in range(int(rng.integers(0, 25)))
            ]  # fmt: skip
            mem.add(f * 0.05, pts)
        t, p = float(rng.uniform(0.5, 2.5)), np.round(rng.uniform(-1, 1, 3), 1 if trial % 3 == 0 else 4)
        v = rng.normal(0, 2, 3)
        T, P, _V, _M, S = (a.copy() for a in mem._cells.arrays())
        want_P, want_S, want_ttc, keep = _current_numpy(T, P, S, t, p, v, mem)
        got_P, got_V, got_ttc = mem.current(t, p, v)
        np.testing.assert_array_equal(got_P, want_P)
        np.testing.assert_array_equal(mem.sensed, want_S)
        assert got_ttc == want_ttc or (math.isnan(got_ttc) and math.isnan(want_ttc))
        assert not got_V.any()
        np.testing.assert_array_equal(mem._cells.arrays()[1], P[keep])  # the others forgotten
