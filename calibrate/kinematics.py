"""Forward kinematics of the three-joint arm, Craig's modified DH.

The transform from frame i-1 to frame i is
``RotX(alpha_{i-1}) . TransX(a_{i-1}) . RotZ(theta_i) . TransZ(d_i)``;
the tip is the origin of frame e (theta_e = 0).  Everything is vectorised:
``params`` may be one 15-vector or a stack ``(P, 15)`` (a swarm), joint
angles ``(N, 3)``; the result is ``(N, 3)`` or ``(P, N, 3)`` metres.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import SupportsFloat, SupportsInt

import numpy as np

from calibrate.params import ALPHA, ZERO, A, D

COUNTS_PER_TURN = 1024


def float3(values: Iterable[SupportsFloat]) -> tuple[float, float, float]:
    """Three numbers (a point in metres, three joint angles) as a tuple of floats.

    Raises
    ------
    ValueError
        Not exactly three values.
    """
    x, y, z = (float(v) for v in values)
    return x, y, z


def int3(values: Iterable[SupportsInt]) -> tuple[int, int, int]:
    """Three counts as a tuple of ints (see :func:`float3`)."""
    a, b, c = (int(v) for v in values)
    return a, b, c


def wrap_deg(angle_deg: np.ndarray | float) -> np.ndarray:
    """Wrap angles into [-180, 180) degrees."""
    return (np.asarray(angle_deg, dtype=float) + 180.0) % 360.0 - 180.0


#: a count stands for the centre of its bin (station.md, revision 2): the
#: chip truncates, so count c means the shaft is between c and c + 1 counts
#: from the encoder's own zero, and the host reads it as c + 1/2
BIN_CENTRE = 0.5


def encoder_angles_deg(
    counts: np.ndarray,
    signs: np.ndarray | tuple[int, int, int] = (1, 1, 1),
    counts_per_turn: int = COUNTS_PER_TURN,
) -> np.ndarray:
    """The encoders' own angles (deg, not wrapped, zeros not applied):
    ``sign_i * (count_i + 1/2) * 360 / counts_per_turn``.

    This is the one place where a count becomes an angle; every other path
    (:func:`counts_to_angles_deg`, :class:`calibrate.arm.ArmModel`, the
    swarms' pose basis) goes through it.
    """
    counts = np.asarray(counts, dtype=float)
    return np.asarray(signs, dtype=float) * (counts + BIN_CENTRE) * (360.0 / counts_per_turn)


def counts_to_angles_deg(
    counts: np.ndarray,
    zeros_deg: np.ndarray,
    signs: np.ndarray | tuple[int, int, int] = (1, 1, 1),
    counts_per_turn: int = COUNTS_PER_TURN,
) -> np.ndarray:
    """Joint angles (deg, wrapped) from encoder counts.

    ``theta_i = wrap(zero_i + sign_i * (count_i + 1/2) * 360 / counts_per_turn)``
    (a count reads as the centre of its bin).  ``counts`` is ``(N, 3)``;
    ``zeros_deg`` is ``(3,)`` or ``(P, 3)``, giving ``(N, 3)`` or ``(P, N, 3)``.
    """
    enc = encoder_angles_deg(counts, signs, counts_per_turn)
    zeros = np.asarray(zeros_deg, dtype=float)
    if zeros.ndim == 2:
        return wrap_deg(zeros[:, None, :] + enc[None, ...])
    return wrap_deg(zeros + enc)


def angles_to_counts(
    angles_deg: np.ndarray,
    zeros_deg: np.ndarray,
    signs: np.ndarray | tuple[int, int, int] = (1, 1, 1),
    counts_per_turn: int = COUNTS_PER_TURN,
) -> np.ndarray:
    """The encoder counts (int) at joint angles, truncated as the chip does.

    The shaft at ``angle`` reads ``floor((angle - zero) * sign / step)``: the
    true angle lies inside the bin the count names, so
    :func:`counts_to_angles_deg` of the result is within half a count of it.
    """
    angles = np.asarray(angles_deg, dtype=float)
    signs = np.asarray(signs, dtype=float)
    raw = (angles - np.asarray(zeros_deg, dtype=float)) * signs / (360.0 / counts_per_turn)
    return np.floor(np.mod(raw, counts_per_turn) + 1e-9).astype(int) % counts_per_turn


def _link(px, py, pz, alpha_rad, a_m, theta_rad, d_m):
    """Apply one modified-DH transform to points expressed in frame i."""
    ct, st = np.cos(theta_rad), np.sin(theta_rad)
    ca, sa = np.cos(alpha_rad), np.sin(alpha_rad)
    # RotZ(theta) . TransZ(d) applied to p
    x1 = ct * px - st * py
    y1 = st * px + ct * py
    z1 = pz + d_m
    # RotX(alpha) . TransX(a)
    return x1 + a_m, ca * y1 - sa * z1, sa * y1 + ca * z1


def forward_kinematics_m(params: np.ndarray, joint_angles_deg: np.ndarray) -> np.ndarray:
    """Tip positions (m) for joint angles (deg), zeros *not* applied.

    Parameters
    ----------
    params : ndarray, shape (15,) or (P, 15)
        Parameter vectors in :data:`calibrate.params.PARAM_NAMES` order
        (deg and m).  The encoder-zero entries are ignored here.
    joint_angles_deg : ndarray, shape (N, 3) or (P, N, 3)
        Joint angles theta_1..theta_3 in degrees.

    Returns
    -------
    ndarray, shape (N, 3) or (P, N, 3)
        Tip positions in frame 0, metres.
    """
    params = np.asarray(params, dtype=float)
    theta = np.deg2rad(np.asarray(joint_angles_deg, dtype=float))
    stacked = params.ndim == 2
    if stacked:
        alpha = np.deg2rad(params[:, ALPHA])[:, None, :]  # (P,1,4)
        a = params[:, A][:, None, :]
        d = params[:, D][:, None, :]
        if theta.ndim == 2:
            theta = np.broadcast_to(theta, (params.shape[0],) + theta.shape)
    else:
        alpha = np.deg2rad(params[ALPHA])
        a = params[A]
        d = params[D]
    zeros = np.zeros(theta.shape[:-1])
    px = py = pz = zeros
    # from the tip frame e back to frame 0
    px, py, pz = _link(px, py, pz, alpha[..., 3], a[..., 3], 0.0, d[..., 3])
    for i in (2, 1, 0):
        px, py, pz = _link(px, py, pz, alpha[..., i], a[..., i], theta[..., i], d[..., i])
    return np.stack([px, py, pz], axis=-1)


def tip_from_counts_m(
    params: np.ndarray,
    counts: np.ndarray,
    signs: np.ndarray | tuple[int, int, int] = (1, 1, 1),
    counts_per_turn: int = COUNTS_PER_TURN,
) -> np.ndarray:
    """Tip positions (m) from encoder counts, using the encoder zeros in ``params``."""
    params = np.asarray(params, dtype=float)
    angles = counts_to_angles_deg(counts, params[..., ZERO], signs, counts_per_turn)
    return forward_kinematics_m(params, angles)
