"""Analytic Jacobian of the tip position with respect to all 15 parameters.

For Craig's modified DH each parameter moves the tip in a simple way
(frame i-1 has origin ``o_{i-1}`` and axes ``x_{i-1}, z_{i-1}``)::

    d p / d alpha_{i-1} = x_{i-1} x (p - o_{i-1})     (per rad)
    d p / d a_{i-1}     = x_{i-1}
    d p / d theta_i     = z_i x (p - o_i)             (per rad)
    d p / d d_i         = z_i
    d p / d zero_i      = d p / d theta_i             (theta_i = zero_i + ...)

Angles are in degrees, so their columns carry a factor pi/180.
"""

from __future__ import annotations

import numpy as np

from calibrate.kinematics import COUNTS_PER_TURN, counts_to_angles_deg
from calibrate.params import ALPHA, N_PARAMS, ZERO, A, D

_DEG = np.pi / 180.0


def _frames(params15: np.ndarray, theta_deg: np.ndarray):
    """Rotations (N,3,3) and origins (N,3) of frames 0..3 and e, plus the
    rotation *before* RotZ(theta) of each link (its x axis equals the
    previous frame's x axis; its z axis is the new joint axis)."""
    n = theta_deg.shape[0]
    alpha = np.deg2rad(params15[ALPHA])
    a = params15[A]
    d = params15[D]
    theta = np.deg2rad(np.concatenate([theta_deg, np.zeros((n, 1))], axis=1))  # e: theta=0
    rot = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    org = np.zeros((n, 3))
    rots = [rot]
    orgs = [org]
    for i in range(4):
        ca, sa = np.cos(alpha[i]), np.sin(alpha[i])
        rx = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
        ct, st = np.cos(theta[:, i]), np.sin(theta[:, i])
        rz = np.zeros((n, 3, 3))
        rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = ct, -st, st, ct, 1.0
        r_alpha = rot @ rx  # (N,3,3)
        org = org + a[i] * r_alpha[:, :, 0]
        rot = r_alpha @ rz
        org = org + d[i] * rot[:, :, 2]
        rots.append(rot)
        orgs.append(org)
    return rots, orgs


def tip_jacobian(
    params15: np.ndarray,
    counts: np.ndarray,
    signs: np.ndarray | tuple[int, int, int] = (1, 1, 1),
    counts_per_turn: int = COUNTS_PER_TURN,
) -> np.ndarray:
    """Jacobian of the tip position (m) w.r.t. the 15 parameters, per pose.

    Parameters
    ----------
    params15 : ndarray, shape (15,)
        Parameters (deg and m, ``PARAM_NAMES`` order).
    counts : ndarray, shape (N, 3)
        Encoder counts.
    signs, counts_per_turn
        Encoder mounting, as in :func:`calibrate.kinematics.counts_to_angles_deg`.

    Returns
    -------
    ndarray, shape (N, 3, 15)
        ``J[k, :, j]`` = d tip_k / d param_j, in m per deg (angles, zeros)
        or m per m (lengths).
    """
    p = np.asarray(params15, dtype=float)
    theta = counts_to_angles_deg(np.asarray(counts, dtype=float), p[ZERO], signs, counts_per_turn)
    return joint_space_jacobian(p, theta)


def joint_space_jacobian(params15: np.ndarray, theta_deg: np.ndarray) -> np.ndarray:
    """As :func:`tip_jacobian`, from joint angles (deg, shape (N, 3)) directly.

    The encoder-zero columns are d tip / d theta_i (m per deg).
    """
    p = np.asarray(params15, dtype=float)
    theta = np.asarray(theta_deg, dtype=float).reshape(-1, 3)
    rots, orgs = _frames(p, theta)
    tip = orgs[4]
    jac = np.zeros((theta.shape[0], 3, N_PARAMS))
    for i in range(4):  # link i+1 (the last is e)
        x_prev = rots[i][:, :, 0]
        jac[:, :, ALPHA.start + i] = np.cross(x_prev, tip - orgs[i]) * _DEG
        jac[:, :, A.start + i] = x_prev
        z_new = rots[i + 1][:, :, 2]
        jac[:, :, D.start + i] = z_new
        if i < 3:
            jac[:, :, ZERO.start + i] = np.cross(z_new, tip - orgs[i + 1]) * _DEG
    return jac
