"""Obstacle worlds: the file schema, the generators, and the ground-truth geometry.

A world file (sitl/worlds/*.yaml) lists obstacles in local NED (the take-off point is the
origin, the ground is the plane down = 0):

- ``{type: cylinder, north_m, east_m, radius_m, height_m}``: a vertical pole standing on the ground;
- ``{type: box, north_m, east_m, down_m, size_m: [n, e, d], yaw_deg}``: centred at (north, east, down);
- ``{type: sphere, north_m, east_m, down_m, radius_m}``;
- ``{type: forest, seed, density_per_m2, radius_m: [min, max], region: {north_m: [a, b], east_m: [a, b]},
  height_m, min_gap_m}``: random poles, at least ``min_gap_m`` apart (surface to surface).

A cylinder, box or sphere may move: ``motion: {type: linear | waypoints | pendulum, ...}``
(:mod:`sitl.motion`); :meth:`World.at` gives the geometry at a simulation time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numba as nb
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from app.core.types import FloatArray
from app.core.yamlio import FieldError, InputError, read_yaml_file, validate_document
from sitl.motion import Motion, check_start

WORLDS_DIR = Path(__file__).resolve().parent / "worlds"
MAX_OBSTACLES = 5000


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Cylinder(_Strict):
    type: Literal["cylinder"]
    north_m: float = Field(ge=-1e4, le=1e4)
    east_m: float = Field(ge=-1e4, le=1e4)
    radius_m: float = Field(gt=0, le=50)
    height_m: float = Field(gt=0, le=500)
    color: tuple[int, int, int] | None = None
    motion: Motion | None = None

    @model_validator(mode="after")
    def _motion(self) -> Cylinder:
        if self.motion is not None:
            check_start(self.motion, np.array([self.north_m, self.east_m, 0.0]), "cylinder")
        return self


class Box(_Strict):
    type: Literal["box"]
    north_m: float = Field(ge=-1e4, le=1e4)
    east_m: float = Field(ge=-1e4, le=1e4)
    down_m: float = Field(ge=-500, le=10)
    size_m: tuple[float, float, float]
    yaw_deg: float = Field(0.0, ge=-360, le=360)
    color: tuple[int, int, int] | None = None
    motion: Motion | None = None

    @model_validator(mode="after")
    def _size(self) -> Box:
        if min(self.size_m) <= 0 or max(self.size_m) > 1000:
            raise ValueError("size_m entries must be in (0, 1000] m")
        if self.motion is not None:
            check_start(self.motion, np.array([self.north_m, self.east_m, self.down_m]), "box")
        return self


class Sphere(_Strict):
    type: Literal["sphere"]
    north_m: float = Field(ge=-1e4, le=1e4)
    east_m: float = Field(ge=-1e4, le=1e4)
    down_m: float = Field(ge=-500, le=10)
    radius_m: float = Field(gt=0, le=100)
    color: tuple[int, int, int] | None = None
    motion: Motion | None = None

    @model_validator(mode="after")
    def _motion(self) -> Sphere:
        if self.motion is not None:
            check_start(self.motion, np.array([self.north_m, self.east_m, self.down_m]), "sphere")
        return self


class Region(_Strict):
    north_m: tuple[float, float]
    east_m: tuple[float, float]

    @model_validator(mode="after")
    def _ordered(self) -> Region:
        if self.north_m[1] <= self.north_m[0] or self.east_m[1] <= self.east_m[0]:
            raise ValueError("region bounds must be [min, max] with min < max")
        if (self.north_m[1] - self.north_m[0]) * (self.east_m[1] - self.east_m[0]) > 1e6:
            raise ValueError("region larger than 1 km^2")
        return self


class Forest(_Strict):
    type: Literal["forest"]
    seed: int = Field(0, ge=0)
    density_per_m2: float = Field(gt=0, le=1.0)
    radius_m: tuple[float, float] = (0.1, 0.4)
    region: Region
    height_m: float = Field(6.0, gt=0, le=100)
    min_gap_m: float = Field(1.2, ge=0, le=20, description="surface-to-surface distance between trees, m")
    keep_clear: list[tuple[float, float, float]] = Field(
        default_factory=lambda: [(0.0, 0.0, 2.0)], description="(north, east, radius) discs without trees"
    )

    @model_validator(mode="after")
    def _radii(self) -> Forest:
        if not 0 < self.radius_m[0] <= self.radius_m[1] <= 5:
            raise ValueError("radius_m must be [min, max] with 0 < min <= max <= 5")
        return self


Obstacle = Annotated[Cylinder | Box | Sphere | Forest, Field(discriminator="type")]


@nb.njit(cache=True, nogil=True)
def _distance_kernel(pn, pe, pd, cyl, box, sph):  # pragma: no cover - compiled
    """:meth:`World.distances` of one point (NED, m), bit for bit: the same operations in the
    same order, obstacle by obstacle."""
    best = math.inf
    for i in range(cyl.shape[0]):
        dr = np.hypot(pn - cyl[i, 0], pe - cyl[i, 1]) - cyl[i, 2]
        dz = max(cyl[i, 3] - pd, pd - cyl[i, 4])
        d = np.hypot(max(dr, 0.0), max(dz, 0.0)) + min(max(dr, dz), 0.0)
        best = min(best, d)
    for i in range(box.shape[0]):
        r0, r1, r2 = pn - box[i, 0], pe - box[i, 1], pd - box[i, 2]
        ln = box[i, 6] * r0 + box[i, 7] * r1
        le = -box[i, 7] * r0 + box[i, 6] * r1
        q0, q1, q2 = abs(ln) - box[i, 3], abs(le) - box[i, 4], abs(r2) - box[i, 5]
        m0, m1, m2 = max(q0, 0.0), max(q1, 0.0), max(q2, 0.0)
        d = np.sqrt(m0 * m0 + m1 * m1 + m2 * m2) + min(max(max(q0, q1), q2), 0.0)
        best = min(best, d)
    for i in range(sph.shape[0]):
        r0, r1, r2 = pn - sph[i, 0], pe - sph[i, 1], pd - sph[i, 2]
        best = min(best, np.sqrt(r0 * r0 + r1 * r1 + r2 * r2) - sph[i, 3])
    return best


class WorldFile(_Strict):
    name: str = Field("world", min_length=1, max_length=100)
    description: str = ""
    obstacles: list[Obstacle] = Field(default_factory=list, max_length=MAX_OBSTACLES)


@dataclass(frozen=True, eq=False)
class World:
    """Ground-truth geometry, as arrays (NED, metres).

    Attributes
    ----------
    cylinders : (n, 5) north, east, radius, down of the top (= -height), down of the bottom (0).
    boxes : (n, 8) centre north/east/down, half sizes n/e/d, cos(yaw), sin(yaw).
    spheres : (n, 4) centre north/east/down, radius.
    colors : (n_cyl + n_box + n_sph, 3) uint8 base colours, cylinders first.
    motions : the moving obstacles, ``(kind, index, motion)`` with kind ``"cylinder"``, ``"box"``
        or ``"sphere"`` and the index into its array; the arrays hold the declared positions.
    """

    name: str
    cylinders: FloatArray
    boxes: FloatArray
    spheres: FloatArray
    colors: np.ndarray
    motions: tuple[tuple[str, int, Motion], ...] = field(default=())

    @property
    def n_obstacles(self) -> int:
        return len(self.cylinders) + len(self.boxes) + len(self.spheres)

    @property
    def moving(self) -> bool:
        return bool(self.motions)

    def at(self, t_s: float) -> World:
        """The geometry at simulation time ``t_s`` (s from the simulation's start): a static
        snapshot (itself when nothing moves)."""
        if not self.motions:
            return self
        c, b, sp = self.cylinders.copy(), self.boxes.copy(), self.spheres.copy()
        for kind, i, m in self.motions:
            o = m.offset(t_s)
            if kind == "cylinder":
                c[i, 0:2] += o[0:2]
                c[i, 3:5] += o[2]
            elif kind == "box":
                b[i, 0:3] += o
            else:
                sp[i, 0:3] += o
        return World(self.name, c, b, sp, self.colors)

    def velocities(self, t_s: float) -> list[tuple[str, int, FloatArray]]:
        """``(kind, index, velocity (3,) NED m/s)`` of each moving obstacle at ``t_s``."""
        return [(kind, i, m.velocity(t_s)) for kind, i, m in self.motions]

    def distance(self, p: FloatArray) -> float:
        """Signed distance (m) from point ``p`` (3,) NED to the nearest obstacle surface (not the
        ground); :meth:`distances` for one point (compiled: the simulator asks at every step)."""
        q = np.asarray(p, dtype=float).reshape(3)
        return float(_distance_kernel(q[0], q[1], q[2], self.cylinders, self.boxes, self.spheres))

    def distances(self, P: FloatArray, chunk: int = 4096) -> FloatArray:
        """Signed distances (n,), m, from points ``P`` (n, 3) NED to the nearest obstacle surface
        (not the ground); inf in a world without obstacles."""
        P = np.asarray(P, dtype=float).reshape(-1, 3)
        out = np.full(len(P), math.inf)
        for i in range(0, len(P), chunk):
            p = P[i : i + chunk, None, :]  # (m, 1, 3) against (1, n_obstacles)
            d = out[i : i + chunk]
            if len(self.cylinders):
                c = self.cylinders[None]
                dr = np.hypot(p[..., 0] - c[..., 0], p[..., 1] - c[..., 1]) - c[..., 2]
                dz = np.maximum(c[..., 3] - p[..., 2], p[..., 2] - c[..., 4])  # >0 above the top or below the bottom
                outside = np.hypot(np.maximum(dr, 0), np.maximum(dz, 0))
                inside = np.minimum(np.maximum(dr, dz), 0.0)
                np.minimum(d, (outside + inside).min(axis=1), out=d)
            if len(self.boxes):
                b = self.boxes[None]
                rel = p - b[..., 0:3]
                ln = b[..., 6] * rel[..., 0] + b[..., 7] * rel[..., 1]
                le = -b[..., 7] * rel[..., 0] + b[..., 6] * rel[..., 1]
                q = np.abs(np.stack([ln, le, rel[..., 2]], axis=-1)) - b[..., 3:6]
                outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
                inside = np.minimum(q.max(axis=-1), 0.0)
                np.minimum(d, (outside + inside).min(axis=1), out=d)
            if len(self.spheres):
                sp = self.spheres[None]
                np.minimum(d, (np.linalg.norm(p - sp[..., 0:3], axis=-1) - sp[..., 3]).min(axis=1), out=d)
        return out

    def free_way(
        self,
        start_m: FloatArray,
        goal_m: FloatArray,
        clearance_m: float,
        cell_m: float = 0.1,
        margin_m: float = 12.0,
        start_radius_m: float = 1.0,
    ) -> bool:
        """Whether a path at the goal's altitude joins ``start_m`` to ``goal_m`` (NED, m) keeping
        ``clearance_m`` from every obstacle: a flood fill over a horizontal grid of ``cell_m``
        around both, ``margin_m`` beyond them (the ground truth behind a "no way" verdict). It
        starts from every free cell within ``start_radius_m`` of ``start_m`` (a vehicle that
        stopped closer than ``clearance_m`` to a trunk can still back away from it)."""
        a, g = np.asarray(start_m, float), np.asarray(goal_m, float)
        lo = np.minimum(a[:2], g[:2]) - margin_m
        hi = np.maximum(a[:2], g[:2]) + margin_m
        ns = np.arange(lo[0], hi[0] + cell_m, cell_m)
        es = np.arange(lo[1], hi[1] + cell_m, cell_m)
        N, E = np.meshgrid(ns, es, indexing="ij")
        P = np.stack([N.ravel(), E.ravel(), np.full(N.size, g[2])], axis=1)
        free = (self.distances(P) >= clearance_m).reshape(N.shape)

        def cell(p: FloatArray) -> tuple[int, int]:
            return round((p[0] - lo[0]) / cell_m), round((p[1] - lo[1]) / cell_m)

        i1, j1 = cell(g)
        reached = free & ((N - a[0]) ** 2 + (E - a[1]) ** 2 <= max(start_radius_m, cell_m) ** 2)
        if not (reached.any() and free[i1, j1]):
            return False
        while True:
            grown = reached.copy()
            grown[1:] |= reached[:-1]
            grown[:-1] |= reached[1:]
            grown[:, 1:] |= reached[:, :-1]
            grown[:, :-1] |= reached[:, 1:]
            grown &= free
            if grown[i1, j1]:
                return True
            if (grown == reached).all():
                return False
            reached = grown

    def surface_points(self, spacing_m: float = 0.2) -> FloatArray:
        """Points (n, 3) on the obstacle surfaces, for plots and tests."""
        pts = []
        for c in self.cylinders:
            n = max(8, int(2 * math.pi * c[2] / spacing_m))
            a = np.linspace(0, 2 * math.pi, n, endpoint=False)
            for z in np.arange(c[4], c[3], -spacing_m):
                pts.append(np.stack([c[0] + c[2] * np.cos(a), c[1] + c[2] * np.sin(a), np.full(n, z)], 1))
        return np.concatenate(pts) if pts else np.zeros((0, 3))


_PALETTE = np.array(
    [
        [139, 90, 43],
        [120, 72, 40],
        [160, 110, 60],
        [200, 60, 50],
        [60, 90, 180],
        [220, 200, 60],
        [90, 90, 90],
    ],
    dtype=np.uint8,
)


def _forest_cylinders(f: Forest) -> list[tuple[float, float, float, float]]:
    """Random poles by dart throwing with a surface gap; deterministic for the seed."""
    rng = np.random.default_rng(f.seed)
    area = (f.region.north_m[1] - f.region.north_m[0]) * (f.region.east_m[1] - f.region.east_m[0])
    target = round(f.density_per_m2 * area)
    trees: list[tuple[float, float, float, float]] = []
    attempts = 0
    while len(trees) < target and attempts < target * 200:
        attempts += 1
        n = rng.uniform(*f.region.north_m)
        e = rng.uniform(*f.region.east_m)
        r = rng.uniform(*f.radius_m)
        if any(math.hypot(n - kn, e - ke) < kr + r for kn, ke, kr in f.keep_clear):
            continue
        if any(math.hypot(n - tn, e - te) < tr + r + f.min_gap_m for tn, te, tr, _ in trees):
            continue
        trees.append((n, e, r, f.height_m))
    return trees


def build_world(wf: WorldFile, seed_override: int | None = None) -> World:
    """Expand generators and pack the geometry into arrays.

    ``seed_override`` replaces every forest generator's seed (benchmarks draw worlds this way).
    """
    cyl: list[list[float]] = []
    box: list[list[float]] = []
    sph: list[list[float]] = []
    cyl_col: list[tuple[int, int, int]] = []
    box_col: list[tuple[int, int, int]] = []
    sph_col: list[tuple[int, int, int]] = []
    motions: list[tuple[str, int, Motion]] = []
    k = 0
    for ob in wf.obstacles:
        if isinstance(ob, Forest):
            f = ob if seed_override is None else ob.model_copy(update={"seed": seed_override})
            for n, e, r, h in _forest_cylinders(f):
                cyl.append([n, e, r, -h, 0.0])
                cyl_col.append(tuple(int(x) for x in _PALETTE[k % 3]))  # type: ignore[arg-type]
                k += 1
        elif isinstance(ob, Cylinder):
            if ob.motion is not None:
                motions.append(("cylinder", len(cyl), ob.motion))
            cyl.append([ob.north_m, ob.east_m, ob.radius_m, -ob.height_m, 0.0])
            cyl_col.append(ob.color or tuple(int(x) for x in _PALETTE[k % len(_PALETTE)]))  # type: ignore[arg-type]
            k += 1
        elif isinstance(ob, Box):
            yaw = math.radians(ob.yaw_deg)
            half = [s / 2 for s in ob.size_m]
            if ob.motion is not None:
                motions.append(("box", len(box), ob.motion))
            box.append([ob.north_m, ob.east_m, ob.down_m, *half, math.cos(yaw), math.sin(yaw)])
            box_col.append(ob.color or tuple(int(x) for x in _PALETTE[3 + k % 4]))  # type: ignore[arg-type]
            k += 1
        elif isinstance(ob, Sphere):
            if ob.motion is not None:
                motions.append(("sphere", len(sph), ob.motion))
            sph.append([ob.north_m, ob.east_m, ob.down_m, ob.radius_m])
            sph_col.append(ob.color or tuple(int(x) for x in _PALETTE[3 + k % 4]))  # type: ignore[arg-type]
            k += 1
    colors = np.array(cyl_col + box_col + sph_col, dtype=np.uint8).reshape(-1, 3)
    return World(
        name=wf.name,
        cylinders=np.array(cyl, dtype=float).reshape(-1, 5),
        boxes=np.array(box, dtype=float).reshape(-1, 8),
        spheres=np.array(sph, dtype=float).reshape(-1, 4),
        colors=colors,
        motions=tuple(motions),
    )


def world_from_geometry(name: str, geometry: dict[str, list[list[float]]]) -> World:
    """The :class:`World` of a flight record's ``world_geometry`` (:func:`app.compose.world_geometry`):
    its colours where the record has them, else the palette's."""
    cyl = np.array(geometry.get("cylinders", []), dtype=float).reshape(-1, 5)
    box = np.array(geometry.get("boxes", []), dtype=float).reshape(-1, 8)
    sph = np.array(geometry.get("spheres", []), dtype=float).reshape(-1, 4)
    n = len(cyl) + len(box) + len(sph)
    colors = np.array(geometry.get("colors", []), dtype=np.uint8).reshape(-1, 3)
    if len(colors) != n:
        colors = np.array([_PALETTE[k % len(_PALETTE)] for k in range(n)], dtype=np.uint8).reshape(-1, 3)
    return World(name=name, cylinders=cyl, boxes=box, spheres=sph, colors=colors)


def resolve_world(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    return WORLDS_DIR / f"{name_or_path}.yaml"


def load_world_file(name_or_path: str | Path) -> WorldFile:
    """Read and validate a world file; raises :class:`app.core.yamlio.InputError`."""
    path = resolve_world(name_or_path)
    wf: WorldFile = validate_document(WorldFile, read_yaml_file(path, "world"), str(path), "world")
    return wf


def load_world(name_or_path: str | Path, seed_override: int | None = None) -> World:
    return build_world(load_world_file(name_or_path), seed_override)


def require_static(world: World, source: str, where: str) -> World:
    """``world`` unless it has moving obstacles, which only the built-in simulator (``rnav
    sim``, the benchmarks) moves; against the MAVLink mock autopilot or PX4 the camera and the
    autopilot's truth would disagree on where they are. ``source``: the world's name or file."""
    if world.moving:
        kinds = ", ".join(f"{k} {i}" for k, i, _ in world.motions)
        raise InputError(
            source,
            "world",
            [FieldError("obstacles.motion", f"moving obstacles ({kinds}) fly in rnav sim only, not {where}")],
        )
    return world


def shipped_worlds() -> list[str]:
    return sorted(p.stem for p in WORLDS_DIR.glob("*.yaml"))
