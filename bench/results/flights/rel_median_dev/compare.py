"""Cells of bench flight logs side by side: ``compare.py DIR [DIR ...]`` (each with a flights.jsonl).

Per cell (world type, speed, controller): goals / flights, c = contacts (obstacle or ground),
fa = false aborts, v = median cruise speed flown (m/s), p = median risk-point precision.
"""

import json
import sys

import numpy as np


def main() -> None:
    data = []
    for d in sys.argv[1:]:
        with open(f"{d}/flights.jsonl") as f:
            data.append({(r := json.loads(line))["key"]: r for line in f})
    cells = sorted({(r["world_type"], r["speed_m_s"], r["controller"]) for rows in data for r in rows.values()})
    print(f"{'cell':30s}" + "".join(f" | {d.rstrip('/').split('/')[-1]:>30s}" for d in sys.argv[1:]))
    for c in cells:
        line = f"{c[0]} {c[1]:g} {c[2]}".ljust(30)
        for rows in data:
            rs = [r for r in rows.values() if (r["world_type"], r["speed_m_s"], r["controller"]) == c]
            if not rs:
                line += " | " + "-".rjust(30)
                continue
            ok = sum(r["success"] for r in rs)
            contacts = sum(r["collided"] for r in rs)  # the flight's cause: ground or obstacle
            fa = sum(r["false_abort"] for r in rs)
            v = np.nanmedian([r["achieved_speed_m_s"] for r in rs])
            p = np.nanmedian([np.nan if r["risk_point_precision"] is None else r["risk_point_precision"] for r in rs])
            line += " | " + f"{ok:2d}/{len(rs):2d} c{contacts} fa{fa} v{v:4.1f} p{p:.3f}".rjust(30)
        print(line)


if __name__ == "__main__":
    main()
