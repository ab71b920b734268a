"""How a stored pose reads, and a refused one: shared by ``armcal capture`` and its interactive session."""

from __future__ import annotations

from calibrate.errors import CaptureRefused, Refusal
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
    where = f"{shown(p.hole)} at {height} mm"
    if p.artefact is not None:
        where = f"{shown(p.artefact)} in {shown(p.artefact_position)}, end {p.artefact_end}"
    return (
        f"stored pose {p.id}{forced}: {where}, elbow {p.elbow} "
        f"(counts {counts}; {p.window_n} readings, spread {p.window_spread_counts} count; "
        f"tip {reply.distance_mm:.1f} mm from the {'hole' if p.artefact is None else 'drawn end'}, "
        f"{reply.model} model); "
        f"{reply.session_poses} in this session, {stored}"
    )


def duplicate_refusal(err: CaptureRefused, repeat_words: str) -> str:
    """The refusal of a pose already captured, with this command line's remedies.

    ``repeat_words`` says how to repeat it on purpose (``give --force``, or
    in the capture session ``type 'force C7 40'``).  Any other refusal is
    returned as the daemon said it.
    """
    d = err.detail
    if err.refusal is not Refusal.DUPLICATE or d.get("pose_id") is None:
        return str(err)
    pid, h = d["pose_id"], d["height_mm"]
    height = f"{float(h):g}" if isinstance(h, int | float | str) else str(h)
    return (f"{d['hole']} at {height} mm with the elbow {d['elbow']} is already captured at this "
            f"station as pose {pid}: take another hole, the other elbow or height, exclude pose {pid} "
            f"('armcal exclude {pid} --reason TEXT'), or {repeat_words} to repeat it on purpose")
