"""Which risk points miss a real surface, and why: the figures behind README's #14 precision notes.

    .venv/bin/python bench/results/flights/rel_median_dev/completed_precision.py \
        [--config config/sim.yaml] forest_medium:7:0 poles:10:3 ...

Flies each bench flight (``world_type:speed:seed``, rnav, nominal, lock-step) with the
perception pipeline's ``process`` wrapped to note, per risk point, whether its depth was
sensed, inferred past the border or completed, the completion's status, and how far past its
fit's band (in widths of the band, disparity) the completed depth lies; prints the fraction of
each kind within ``PRECISION_TOLERANCE_M`` (0.3 m) of a real surface (the simulator's truth, as the
bench's precision).
"""

from __future__ import annotations

import argparse

import numpy as np

import app.core.perception.pipeline as pipeline
from app.flight.runtime import build_nmpc
from app.records.truth import PRECISION_TOLERANCE_M
from app.simulate import fly_simulated
from app.verify.bench.flights import FlightSpec, flight_inputs

rows: list[tuple[float, ...]] = []
_process = pipeline.Perception.process


def _noting(self, frame, state, rel, keep_maps=False):  # type: ignore[no-untyped-def]
    res, dbg = _process(self, frame, state, rel, keep_maps)
    status = res.diagnostics.get("completion")
    lo, hi = self.completion._support or (np.nan, np.nan)
    for p in res.points:
        kind = 0 if p.sensed else 1 if p.inferred else 2
        rows.append((kind, float(status == "ok"), float(p.depth_m), lo, hi, *p.p_world_m))
    return res, dbg


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="sim")
    ap.add_argument("flights", nargs="+")
    args = ap.parse_args()
    pipeline.Perception.process = _noting  # type: ignore[method-assign]
    for arg in args.flights:
        wt, speed, seed = arg.split(":")
        spec = FlightSpec(wt, float(speed), "rnav", "nominal", int(seed))
        settings, mission, world, _ = flight_inputs(spec, args.config)
        rows.clear()
        res = fly_simulated(settings, mission, world, seed=int(seed), nmpc=build_nmpc(settings), stop_on_collision=True)
        a = np.array(rows, dtype=float).reshape(-1, 8)
        near = world.distances(a[:, 5:8]) <= PRECISION_TOLERANCE_M
        kind, fresh, depth, lo, hi = a[:, 0], a[:, 1] > 0, a[:, 2], a[:, 3], a[:, 4]
        print(f"{arg}: {res.summary.mission_state}, {len(a)} points, {near.mean():.3f} on a real surface")
        for name, m in (("sensed", kind == 0), ("inferred", kind == 1), ("completed", kind == 2)):
            if m.any():
                print(f"  {name:10s} {m.mean():5.0%} of the points, {near[m].mean():.3f} on a surface")
        comp = (kind == 2) & fresh
        widths = (lo - 1.0 / depth) / (hi - lo)
        for w0, w1 in ((-9, 0.5), (0.5, 1), (1, 1.5), (1.5, 2), (2, 9)):
            m = comp & (widths >= w0) & (widths < w1)
            if m.any():
                print(f"    completed {w0:4.1f}-{w1:3.1f} band widths past the fit: {m.sum():5d}, {near[m].mean():.3f}")


if __name__ == "__main__":
    main()
