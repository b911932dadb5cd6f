"""The risk memory's points as arrays, one row per ``merge_m`` grid cell, kept incrementally.

:class:`~app.core.perception.ttc.RiskMemory` is asked for its points at the control rate
(200 Hz) and handed new ones at the camera's (~110 frames/s over both perception loops, ~500
cells): rebuilding the arrays from a dict after every frame cost more than the rest of the
memory together. Here a new cell appends a row, a cell seen again is rewritten in place, and
forgetting compacts the rows, so the rows keep the order the dict of cells had (a cell's
first insertion; the ranking's stable sort breaks ties by it).

Each row may belong to an object track ``(source, id)``; a track's velocity and whether it
has ever moved are kept once per track (a slot), and a track is forgotten with its last row.
"""

from __future__ import annotations

from itertools import compress

import numpy as np

from app.core.types import FloatArray

Key = tuple[int, int, int]
TrackKey = tuple[str, int]


class CellTable:
    """Rows of (time seen s, point (3,) NED m, sensed bool, track or none), keyed by grid cell."""

    def __init__(self, capacity: int = 256) -> None:
        self._reset(capacity)

    def _reset(self, capacity: int) -> None:
        self._row: dict[Key, int] = {}
        self._keys: list[Key] = []
        self._t = np.zeros(capacity)
        self._p = np.zeros((capacity, 3))
        self._s = np.zeros(capacity, dtype=bool)
        self._slot = np.full(capacity, -1, dtype=np.int64)  # the row's track slot, -1: none
        self._n = 0
        # Tracks: slot per track, its rows' keys, velocity (3,) m/s and moved flag per slot.
        self._track_slot: dict[TrackKey, int] = {}
        self._slot_track: list[TrackKey | None] = []
        self._free: list[int] = []
        self._track_cells: dict[TrackKey, set[Key]] = {}
        self._tv = np.zeros((16, 3))
        self._tm = np.zeros(16, dtype=bool)
        self._vm: tuple[FloatArray, np.ndarray] | None = None  # rows' (V, M), after a change
        self.any_velocity = self.any_transient = False

    def __len__(self) -> int:
        return self._n

    def clear(self) -> None:
        self._reset(len(self._t))

    def has_track(self, track: TrackKey) -> bool:
        return track in self._track_cells

    def put(self, key: Key, t_s: float, p_m: FloatArray, sensed: bool, track: TrackKey | None) -> None:
        """The newest point of cell ``key``: rewrites its row (same place) or appends one. A
        track that loses its last row is forgotten."""
        r = self._row.get(key)
        if r is None:
            r = self._n
            if r == len(self._t):
                self._grow()
            self._row[key] = r
            self._keys.append(key)
            self._n += 1
        else:
            old = int(self._slot[r])
            if old >= 0:
                old_track = self._slot_track[old]
                assert old_track is not None
                if old_track != track:
                    self._drop_cell(old_track, key)
        self._t[r] = t_s
        self._p[r] = p_m
        self._s[r] = sensed
        self._slot[r] = -1 if track is None else self._slot_of(track)
        if track is not None:
            self._track_cells[track].add(key)
        self._vm = None

    def set_track(self, track: TrackKey, v_m_s: FloatArray, moved: bool) -> None:
        """A track's velocity (3,) m/s now; ``moved``: it moves now (a track that has moved stays
        marked until forgotten). Only for a track with rows."""
        s = self._track_slot[track]
        self._tv[s] = v_m_s
        self._tm[s] |= moved
        self._vm = None

    def arrays(self) -> tuple[FloatArray, FloatArray, FloatArray, np.ndarray, np.ndarray]:
        """Views of the rows: times (n,) s, points (n, 3) NED m, velocities (n, 3) m/s (their
        track's, zero for none), transient (n,) bool (of a track that has moved), sensed (n,)
        bool. Valid until the next change; :attr:`any_velocity` and :attr:`any_transient` say
        whether any row has a velocity, any is transient."""
        n = self._n
        if self._vm is None:
            slot = self._slot[:n]
            has = slot >= 0
            V = np.zeros((n, 3))
            M = np.zeros(n, dtype=bool)
            if has.any():
                V[has] = self._tv[slot[has]]
                M[has] = self._tm[slot[has]]
            self._vm = (V, M)
            self.any_velocity, self.any_transient = bool(V.any()), bool(M.any())
        return self._t[:n], self._p[:n], self._vm[0], self._vm[1], self._s[:n]

    def keep(self, keep: np.ndarray) -> None:
        """Keep the rows where ``keep`` (n,) bool, in their order; forget the others."""
        n = self._n
        for r in np.flatnonzero(~keep).tolist():
            key = self._keys[r]
            del self._row[key]
            s = int(self._slot[r])
            if s >= 0:
                track = self._slot_track[s]
                assert track is not None
                self._drop_cell(track, key)
        idx = np.flatnonzero(keep)
        m = len(idx)
        self._t[:m] = self._t[:n][idx]
        self._p[:m] = self._p[:n][idx]
        self._s[:m] = self._s[:n][idx]
        self._slot[:m] = self._slot[:n][idx]
        self._keys = list(compress(self._keys, keep.tolist()))
        self._row = dict(zip(self._keys, range(m), strict=True))
        self._n = m
        if self._vm is not None:
            self._vm = (self._vm[0][keep], self._vm[1][keep])
            self.any_velocity = self.any_velocity and bool(self._vm[0].any())
            self.any_transient = self.any_transient and bool(self._vm[1].any())

    def _slot_of(self, track: TrackKey) -> int:
        s = self._track_slot.get(track)
        if s is not None:
            return s
        if self._free:
            s = self._free.pop()
            self._slot_track[s] = track
        else:
            s = len(self._slot_track)
            self._slot_track.append(track)
            if s == len(self._tv):
                self._tv = np.concatenate([self._tv, np.zeros_like(self._tv)])
                self._tm = np.concatenate([self._tm, np.zeros_like(self._tm)])
        self._tv[s] = 0.0
        self._tm[s] = False
        self._track_slot[track] = s
        self._track_cells[track] = set()
        return s

    def _drop_cell(self, track: TrackKey, key: Key) -> None:
        """``key`` no longer holds a point of ``track``; a track without cells is forgotten."""
        cells = self._track_cells[track]
        cells.discard(key)
        if not cells:
            del self._track_cells[track]
            s = self._track_slot.pop(track)
            self._slot_track[s] = None
            self._free.append(s)

    def _grow(self) -> None:
        c = 2 * len(self._t)
        self._t = np.resize(self._t, c)
        self._p = np.resize(self._p, (c, 3))
        self._s = np.resize(self._s, c)
        self._slot = np.resize(self._slot, c)
