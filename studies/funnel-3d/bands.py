#!/usr/bin/env python3
"""Slope of a funnel heap's side view in bands across the platform.

Reads the `profile.csv` (x_um,height_um) and `metrics.json` that
`recoater dem funnel --out DIR` writes, and prints for each flank the
least-squares slope of the silhouette (degrees from the horizontal) in
bands a tenth of the platform wide, from the edge inwards, the
silhouette's highest point in the last d_max before the edge band's
outer end ("height at the edge"), and where the
flank's steepest slope sits (`steepest_at`: its window's centre from the
platform's centre, fraction of half the platform). The edge band starts
one largest diameter inside the edge, as the heap's own measures do.

    python3 bands.py DIR [DIR ...]
"""
import csv
import json
import math
import sys
from pathlib import Path


def slope_deg(pts):
    """Angle of the least-squares line through pts, degrees; None if < 2."""
    if len(pts) < 2:
        return None
    n = len(pts)
    mx = sum(p[0] for p in pts) / n
    my = sum(p[1] for p in pts) / n
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    sxy = sum((p[0] - mx) * (p[1] - my) for p in pts)
    return math.degrees(math.atan(abs(sxy / sxx)))


def largest_diameter_um(powder):
    """The largest diameter of a sieve range or of a monodisperse powder."""
    if "sieve" in powder:
        return powder["sieve"]["max_um"]
    if "mono" in powder:
        return powder["mono"]["d_um"]
    sys.exit(f"bands.py: a sieve range or a monodisperse powder, not {powder}")


def report(run_dir):
    run_dir = Path(run_dir)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    params = metrics["params"]
    half = 0.5 * params["platform_um"]
    d_max = largest_diameter_um(params["powder"])
    with open(run_dir / "profile.csv", newline="") as f:
        prof = [(float(r["x_um"]), float(r["height_um"])) for r in csv.DictReader(f)]
    at = metrics.get("steepest_at", [])
    print(f"{run_dir}: steepest {metrics['steepest_deg']:.1f}°, platform {2 * half:.0f} µm")
    for i, (side, sign) in enumerate((("left", -1.0), ("right", 1.0))):
        cells = []
        for k in range(5):
            outer = half - d_max if k == 0 else half * (1.0 - 0.2 * k)
            inner = half * (0.8 - 0.2 * k)
            pts = [(x, h) for x, h in prof if inner <= sign * x < outer]
            a = slope_deg(pts)
            cells.append("  -  " if a is None else f"{a:4.1f}°")
        edge = [h for x, h in prof if half - 2 * d_max <= sign * x < half - d_max]
        h_edge = max(edge) if edge else float("nan")
        where = f", steepest at {at[i]:.2f}" if i < len(at) else ""
        print(
            f"  {side:5s} bands edge→centre: {' '.join(cells)}; "
            f"height at the edge {h_edge:.0f} µm ({h_edge / (2 * half):.3f} L){where}"
        )


if __name__ == "__main__":
    for d in sys.argv[1:]:
        report(d)
