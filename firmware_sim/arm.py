"""The simulated true arm behind the board's encoders (pure computation).

The arm is a 15-vector of true parameters (link geometry and the true encoder
mounting zeros).  Its pose is set by plate hole, height and elbow (inverse
kinematics of the TRUE arm) or by joint angles; the encoders read the
truncated 10-bit counts of the true joint angles, through each encoder's own
static errors when it has any (:mod:`firmware_sim.encoders`: the INL's
harmonics, an off-centre magnet).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrate.arm import ArmModel
from calibrate.errors import InputError
from calibrate.ik import inverse_kinematics_deg
from calibrate.kinematics import float3, int3, wrap_deg
from calibrate.station import StationConfig, plate_hole
from firmware_sim.encoders import PERFECT, PERFECT_ENCODERS, EncoderImperfections

DEFAULT_POSE = ("E8", 0.0, "up")


@dataclass(frozen=True)
class ArmPose:
    """One pose of the true arm: joint angles, the counts they read, the true tip.

    ``positions_counts`` is the position each chip reads (counts, 0..1024,
    its static errors included) that ``counts`` truncates.
    """

    angles_deg: tuple[float, float, float]
    counts: tuple[int, int, int]
    tip_m: tuple[float, float, float]
    hole: str | None = None
    height_mm: float | None = None
    elbow: str | None = None
    positions_counts: tuple[float, float, float] | None = None


class SimulatedArm:
    """The true arm: pose in, encoder counts out.

    Parameters
    ----------
    station : StationConfig
        Plate, joint limits, encoder signs and resolution.
    true_params : ndarray, shape (15,)
        The true arm (deg and m, ``PARAM_NAMES`` order); entries 12..14 are the
        true encoder zeros.
    """

    def __init__(self, station: StationConfig, true_params: np.ndarray) -> None:
        p = np.asarray(true_params, dtype=float)
        if p.shape != (15,) or not np.all(np.isfinite(p)):
            raise ValueError("true_params must be 15 finite numbers")
        self.station = station
        self.true_params = p
        self._arm = ArmModel.of(p, station)
        self.encoders: tuple[EncoderImperfections, ...] = PERFECT_ENCODERS
        self.encoders_perfect = True
        """Whether every encoder is perfect (the board then reads the pose's counts as they are)."""
        self.pose = self._pose_from_angles(np.zeros(3))

    def _pose_from_angles(self, angles_deg: np.ndarray, hole: str | None = None,
                          height_mm: float | None = None, elbow: str | None = None) -> ArmPose:
        a = wrap_deg(np.asarray(angles_deg, dtype=float).reshape(3))
        arm = self._arm
        step_deg = 360.0 / arm.counts_per_turn
        exact = np.mod((a - arm.zeros_deg) * np.asarray(arm.signs, dtype=float) / step_deg, arm.counts_per_turn)
        # truncated as the chip does: the angle read lies inside the bin the count names
        counts, read = arm.counts_of(a), exact
        if not self.encoders_perfect:
            read = np.array([enc.position_read(float(x)) if enc.has_static_error else float(x)
                             for enc, x in zip(self.encoders, exact)])
            counts = np.where([enc.has_static_error for enc in self.encoders],
                              np.floor(read + 1e-9).astype(int) % arm.counts_per_turn, counts)
        tip = arm.tip_from_angles_m(a)
        return ArmPose(angles_deg=float3(a), counts=int3(counts), tip_m=float3(tip),
                       hole=hole, height_mm=height_mm, elbow=elbow, positions_counts=float3(read))

    def set_encoders(self, encoders: tuple[EncoderImperfections, ...]) -> ArmPose:
        """Give the three encoders these imperfections; the pose is read again through them."""
        if len(encoders) != 3:
            raise ValueError("give the imperfections of three encoders")
        self.encoders = tuple(encoders)
        self.encoders_perfect = all(enc == PERFECT for enc in self.encoders)
        pose = self.pose
        self.pose = self._pose_from_angles(np.array(pose.angles_deg), pose.hole, pose.height_mm, pose.elbow)
        return self.pose

    def set_joint_angles_deg(self, angles_deg: tuple[float, float, float]) -> ArmPose:
        """Put the joints at ``angles_deg`` (degrees, any range; wrapped)."""
        a = np.asarray(angles_deg, dtype=float)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise ValueError("joint angles must be three finite numbers (degrees)")
        self.pose = self._pose_from_angles(a)
        return self.pose

    def set_seat(self, position: str, end: str, elbow: str, length_mm: float) -> ArmPose:
        """Rest the tip in end ``end`` ("A" or "B") of a bar of true length ``length_mm`` placed in
        ``position`` (:data:`calibrate.artefact.POSITIONS`).

        Raises
        ------
        InputError
            Unknown position or end, a bar that does not fit it, or an end out of reach.
        """
        from calibrate.artefact import ENDS, end_points_m
        from calibrate.artefact import position as named_position

        if end not in ENDS:
            raise InputError(f"end must be 'A' or 'B', not {end!r}")
        try:
            ends = end_points_m(self.station, named_position(position), float(length_mm))
        except ValueError as err:
            raise InputError(str(err)) from None
        angles = inverse_kinematics_deg(self.true_params, np.array(ends[ENDS.index(end)]), elbow, self.station)
        self.pose = self._pose_from_angles(angles, elbow=elbow)
        return self.pose

    def set_pose(self, hole: str, height_mm: float, elbow: str) -> ArmPose:
        """Rest the tip in ``hole`` at plate height ``height_mm`` with the given elbow.

        Raises
        ------
        InputError
            Unknown hole or height, or a pose the true arm cannot reach.
        ValueError
            An elbow other than ``"up"``/``"down"``.
        """
        target = plate_hole(self.station.plate, hole, height_mm)
        angles = inverse_kinematics_deg(self.true_params, np.array(target.position_m), elbow, self.station)
        self.pose = self._pose_from_angles(
            angles, hole=target.label, height_mm=target.height_mm, elbow=elbow
        )
        return self.pose
