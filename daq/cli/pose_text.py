"""How a stored pose reads, and a refused one: shared by ``armcal capture`` and its interactive session."""

from __future__ import annotations

from typing import Any

from calibrate.errors import CaptureRefused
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


def duplicate_refusal(err: CaptureRefused, repeat_words: str) -> str:
    """The refusal of a pose already captured, with this command line's remedies.

    ``repeat_words`` says how to repeat it on purpose (``give --force``, or
    in the capture session ``type 'force C7 40'``).  Any other refusal is
    returned as the daemon said it.
    """
    d = err.detail
    if d.get("reason") != "duplicate" or d.get("pose_id") is None:
        return str(err)
    pid = d["pose_id"]
    return (f"{d['hole']} at {float(d['height_mm']):g} mm with the elbow {d['elbow']} is already captured at this "
            f"station as pose {pid}: take another hole, the other elbow or height, exclude pose {pid} "
            f"('armcal exclude {pid} --reason TEXT'), or {repeat_words} to repeat it on purpose")
