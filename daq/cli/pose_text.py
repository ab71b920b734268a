"""How a stored pose reads: one line, shared by ``armcal capture`` and its interactive session."""

from __future__ import annotations

from calibrate.readiness import calibration_readiness
from daq.display import shown
from daq.service.replies import CaptureReply


def describe_pose(reply: CaptureReply) -> str:
    """One line for a stored pose (the daemon's capture reply)."""
    p = reply.pose
    counts = " ".join(str(c) for c in p.counts)
    forced = " FORCED" if p.forced else ""
    if p.purpose == "verification":
        forced += " (verification)"
    possible = calibration_readiness(reply.pose_count).summary()
    stored = f"{reply.pose_count} stored, {possible}"
    if p.purpose == "verification":
        stored = f"{reply.verification_count} verification poses stored ({reply.pose_count} for calibration)"
    height = "-" if p.height_mm is None else f"{p.height_mm:g}"
    return (
        f"stored pose {p.id}{forced}: {shown(p.hole)} at {height} mm, elbow {p.elbow} "
        f"(counts {counts}; {p.window_n} readings, spread {p.window_spread_counts} count; "
        f"tip {reply.distance_mm:.1f} mm from the hole, {reply.model} model); "
        f"{reply.session_poses} in this session, {stored}"
    )
