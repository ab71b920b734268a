"""How a stored pose reads: one line, shared by ``armcal capture`` and its interactive session."""

from __future__ import annotations

from typing import Any

from calibrate.readiness import calibration_readiness
from daq.display import shown


def describe_pose(result: dict[str, Any]) -> str:
    """One line for a stored pose."""
    p = result["pose"]
    counts = " ".join(str(p[f"count{i}"]) for i in (1, 2, 3))
    forced = " FORCED" if p.get("forced") else ""
    if p.get("purpose") == "verification":
        forced += " (verification)"
    possible = calibration_readiness(result["pose_count"]).summary()
    stored = f"{result['pose_count']} stored, {possible}"
    if p.get("purpose") == "verification":
        stored = f"{result.get('verification_count')} verification poses stored ({result['pose_count']} for calibration)"
    return (
        f"stored pose {p['id']}{forced}: {shown(p['hole'])} at {p['height_mm']:g} mm, elbow {p['elbow']} "
        f"(counts {counts}; {p['window_n']} readings, spread {p['window_spread_counts']} count; "
        f"tip {result['distance_mm']:.1f} mm from the hole, {result['model']} model); "
        f"{result['session_poses']} in this session, {stored}"
    )
