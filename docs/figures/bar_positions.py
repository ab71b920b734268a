"""Draw the bar positions of :data:`calibrate.artefact.POSITIONS` over the plate: docs/figures/bar-positions.svg.

    python3 docs/figures/bar_positions.py [--length-mm 200]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from calibrate.artefact import POSITIONS, end_points_m
from calibrate.station import StationConfig, all_holes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--length-mm", type=float, default=200.0)
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("bar-positions.svg"))
    args = ap.parse_args()
    station = StationConfig()
    plt.rcParams["svg.hashsalt"] = "armcal"  # the same file for the same figure
    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(projection="3d")
    holes = all_holes(station.plate, 0.0)
    ax.scatter([h.x_m * 1e3 for h in holes], [h.y_m * 1e3 for h in holes], [0.0] * len(holes), s=2, c="0.6")
    for p in POSITIONS:
        a, b = (tuple(v * 1e3 for v in e) for e in end_points_m(station, p, args.length_mm))
        ax.plot([a[0], b[0]], [a[1], b[1]], [a[2], b[2]], lw=2.5)
        ax.scatter(*a, marker="o", c="k", s=12)
        ax.text(*a, f" {p.name} A", fontsize=8)
        ax.text(*b, " B", fontsize=7)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(f"a {args.length_mm:g} mm bar in positions P1-P7 over the plate (grey: holes at 0 mm)")
    ax.view_init(elev=22, azim=-60)
    fig.savefig(args.out, metadata={"Date": None})
    print(args.out)


if __name__ == "__main__":
    main()
