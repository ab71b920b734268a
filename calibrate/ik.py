"""Inverse kinematics of the three-joint arm, for any parameter vector.

Elbow convention
----------------
``"up"`` means theta_3 > 0, ``"down"`` means theta_3 < 0 (``elbow_of`` calls
theta_3 = 0 "down").  With the nominal
model (alpha1 = -90 deg) a positive theta_3 puts joint 3 above the straight
line from joint 2 to the tip, hence the name.  theta_3 = 0 (arm fully
stretched) is a singularity that no plate hole needs.

The solution is found by Newton iteration on the three joint angles, seeded
from the closed-form solution of the nominal geometry (zero lateral offset
``d2 + d3 + de``, ``alpha1 = -90``, other twists zero), so it works for a
perturbed arm too.  It converges to well under 1e-9 m or raises.
"""

from __future__ import annotations

import numpy as np

from calibrate.errors import InputError
from calibrate.kinematics import forward_kinematics_m, wrap_deg
from calibrate.params import INDEX
from calibrate.station import StationConfig

ELBOWS = ("up", "down")
TOLERANCE_M = 1e-11
_MAX_ITER = 60


def elbow_of(angles_deg: np.ndarray) -> str | np.ndarray:
    """The elbow configuration of joint angles: ``"up"`` (theta3 > 0) or ``"down"``.

    Parameters
    ----------
    angles_deg : array_like, shape (3,) or (N, 3)
        Joint angles in degrees.

    Returns
    -------
    str or ndarray of str
        ``"up"`` or ``"down"`` per pose.
    """
    a = np.asarray(angles_deg, dtype=float)
    t3 = wrap_deg(a[..., 2])
    out = np.where(t3 > 0, "up", "down")
    return str(out) if out.ndim == 0 else out


def _seed_deg(params15: np.ndarray, tip_m: np.ndarray, elbow: str) -> np.ndarray:
    """Closed-form solution for the idealised geometry of ``params15``."""
    p = params15
    a0, d1 = p[INDEX["a0"]], p[INDEX["d1"]]
    a2, a3 = p[INDEX["a2"]], p[INDEX["a3"]]
    q = tip_m - np.array([a0, 0.0, d1])
    r = np.hypot(q[0], q[1])
    h = q[2]
    c3 = (r * r + h * h - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
    if abs(c3) < 1.0 + 1e-3:  # a perturbed arm reaches a little further or less far:
        c3 = float(np.clip(c3, -1.0 + 1e-9, 1.0 - 1e-9))  # let Newton decide near the edge
    else:
        raise InputError(
            f"tip position {np.round(tip_m, 6).tolist()} m is out of the arm's reach "
            f"(distance {np.hypot(r, h):.4f} m from joint 2; reach "
            f"{abs(a2 - a3):.4f}..{a2 + a3:.4f} m)"
        )
    t3 = np.arccos(c3) * (1.0 if elbow == "up" else -1.0)
    # planar frame: (u_x, u_y) = (r, -h)
    t2 = np.arctan2(-h, r) - np.arctan2(a3 * np.sin(t3), a2 + a3 * np.cos(t3))
    t1 = np.arctan2(q[1], q[0])
    return np.rad2deg([t1, t2, t3])


def _joint_jacobian(params15: np.ndarray, theta_deg: np.ndarray, step_deg: float = 1e-5) -> np.ndarray:
    """d tip / d theta (m/deg), central differences, one vectorised call."""
    probes = np.repeat(theta_deg[None, :], 6, axis=0)
    for j in range(3):
        probes[2 * j, j] += step_deg
        probes[2 * j + 1, j] -= step_deg
    tips = forward_kinematics_m(params15, probes)
    return ((tips[0::2] - tips[1::2]) / (2.0 * step_deg)).T


def inverse_kinematics_deg(
    params15: np.ndarray,
    tip_m: np.ndarray,
    elbow: str,
    station: StationConfig,
) -> np.ndarray:
    """Joint angles that put the tip of the arm ``params15`` at ``tip_m``.

    Parameters
    ----------
    params15 : ndarray, shape (15,)
        The arm's parameters (deg and m, ``PARAM_NAMES`` order); the encoder
        zeros are not used (angles are joint angles, not counts).
    tip_m : array_like, shape (3,)
        Target tip position in frame 0, metres.
    elbow : {"up", "down"}
        ``"up"``: theta_3 > 0; ``"down"``: theta_3 < 0.
    station : StationConfig
        Supplies the joint limits.

    Returns
    -------
    ndarray, shape (3,)
        theta_1..theta_3 in degrees, wrapped to [-180, 180), with
        ``|forward_kinematics_m(params15, angles) - tip_m| < 1e-9`` m.

    Raises
    ------
    InputError
        When the point is out of reach, the requested elbow cannot reach it,
        or the solution violates a joint limit.
    ValueError
        For an ``elbow`` other than ``"up"``/``"down"``.
    """
    if elbow not in ELBOWS:
        raise ValueError(f"elbow must be 'up' or 'down', not {elbow!r}")
    p = np.asarray(params15, dtype=float)
    target = np.asarray(tip_m, dtype=float).reshape(3)
    if not np.all(np.isfinite(target)):
        raise InputError(f"tip position {target.tolist()} is not finite")
    theta = _seed_deg(p, target, elbow)
    err = np.inf
    for _ in range(_MAX_ITER):
        res = forward_kinematics_m(p, theta[None, :])[0] - target
        err = float(np.linalg.norm(res))
        if err < TOLERANCE_M:
            break
        jac = _joint_jacobian(p, theta)
        step, *_ = np.linalg.lstsq(jac, -res, rcond=None)
        # limit a step to 10 degrees per joint to stay in the seed's branch
        big = np.max(np.abs(step))
        if big > 10.0:
            step *= 10.0 / big
        theta = theta + step
    if err >= 1e-9:
        raise InputError(
            f"tip position {np.round(target, 6).tolist()} m cannot be reached with the elbow "
            f"{elbow} (closest {err * 1e3:.3f} mm)"
        )
    theta = wrap_deg(theta)
    if elbow_of(theta) != elbow:
        raise InputError(
            f"tip position {np.round(target, 6).tolist()} m cannot be reached with the elbow {elbow}"
        )
    for i, (lo, hi) in enumerate(station.arm.joint_limits_deg):
        if not lo <= theta[i] <= hi:
            raise InputError(
                f"tip position {np.round(target, 6).tolist()} m with the elbow {elbow} needs "
                f"theta{i + 1} = {theta[i]:.2f} deg, outside the joint limit [{lo:g}, {hi:g}] deg"
            )
    return theta


def refine_batch_deg(params15: np.ndarray, tips_m: np.ndarray, seed_deg: np.ndarray,
                     iterations: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Newton iterations for many points at once, from nearby joint angles.

    Parameters
    ----------
    params15 : ndarray (15,)
        The arm.
    tips_m : ndarray (N, 3)
        Target tip positions, metres.
    seed_deg : ndarray (N, 3)
        Starting joint angles (e.g. the nominal arm's solution).

    Returns
    -------
    (angles_deg (N, 3), error_m (N,))
        The refined angles (wrapped) and the remaining distance to each target.
    """
    from calibrate.jacobian import joint_space_jacobian
    from calibrate.params import ZERO

    p = np.asarray(params15, dtype=float)
    target = np.asarray(tips_m, float).reshape(-1, 3)
    theta = np.asarray(seed_deg, float).reshape(-1, 3).copy()
    for _ in range(iterations):
        res = forward_kinematics_m(p, theta) - target
        if np.max(np.abs(res), initial=0.0) < TOLERANCE_M:
            break
        jac = joint_space_jacobian(p, theta)[:, :, ZERO]  # m per deg
        step = np.linalg.solve(jac, -res[:, :, None])[:, :, 0]
        big = np.max(np.abs(step), axis=1, keepdims=True)
        step = np.where(big > 10.0, step * 10.0 / np.maximum(big, 1e-300), step)
        theta = theta + step
    err = np.linalg.norm(forward_kinematics_m(p, theta) - target, axis=1)
    return wrap_deg(theta), err


def _seed_many_deg(params15: np.ndarray, tips_m: np.ndarray, elbow: str) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_seed_deg` for many points: (angles_deg (N, 3), in reach (N,) bool)."""
    p = params15
    a0, d1 = p[INDEX["a0"]], p[INDEX["d1"]]
    a2, a3 = p[INDEX["a2"]], p[INDEX["a3"]]
    q = tips_m - np.array([a0, 0.0, d1])
    r = np.hypot(q[:, 0], q[:, 1])
    h = q[:, 2]
    c3 = (r * r + h * h - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
    reach = np.abs(c3) < 1.0 + 1e-3
    c3 = np.clip(c3, -1.0 + 1e-9, 1.0 - 1e-9)
    t3 = np.arccos(c3) * (1.0 if elbow == "up" else -1.0)
    t2 = np.arctan2(-h, r) - np.arctan2(a3 * np.sin(t3), a2 + a3 * np.cos(t3))
    t1 = np.arctan2(q[:, 1], q[:, 0])
    return np.rad2deg(np.stack([t1, t2, t3], axis=1)), reach


def inverse_kinematics_many_deg(params15: np.ndarray, tips_m: np.ndarray, elbow: str,
                                station: StationConfig) -> tuple[np.ndarray, np.ndarray]:
    """:func:`inverse_kinematics_deg` for many points in one vectorised pass.

    The same seed, Newton steps (limited to 10 degrees per joint) and checks
    (reach, tolerance, elbow, joint limits), applied to every point at once;
    a point that :func:`inverse_kinematics_deg` would refuse is marked
    instead of raising.

    Parameters
    ----------
    params15 : ndarray, shape (15,)
        The arm (deg and m).
    tips_m : array_like, shape (N, 3)
        Target tip positions in frame 0, metres.
    elbow : {"up", "down"}
    station : StationConfig
        Supplies the joint limits.

    Returns
    -------
    (angles_deg (N, 3), reached (N,) bool)
        theta_1..theta_3 in degrees, wrapped to [-180, 180), where
        ``reached``; NaN elsewhere.
    """
    if elbow not in ELBOWS:
        raise ValueError(f"elbow must be 'up' or 'down', not {elbow!r}")
    p = np.asarray(params15, dtype=float)
    target = np.asarray(tips_m, dtype=float).reshape(-1, 3)
    theta, ok = _seed_many_deg(p, target, elbow)
    ok &= np.all(np.isfinite(target), axis=1)
    todo = ok.copy()
    for _ in range(_MAX_ITER):
        idx = np.flatnonzero(todo)
        if idx.size == 0:
            break
        res = forward_kinematics_m(p, theta[idx]) - target[idx]
        moving = np.linalg.norm(res, axis=1) >= TOLERANCE_M
        todo[idx[~moving]] = False
        idx, res = idx[moving], res[moving]
        if idx.size == 0:
            break
        probes = np.repeat(theta[idx][:, None, :], 6, axis=1)  # (M, 6, 3)
        for j in range(3):
            probes[:, 2 * j, j] += 1e-5
            probes[:, 2 * j + 1, j] -= 1e-5
        tips = forward_kinematics_m(p, probes.reshape(-1, 3)).reshape(-1, 6, 3)
        jac = ((tips[:, 0::2] - tips[:, 1::2]) / 2e-5).transpose(0, 2, 1)  # (M, xyz, joint) m/deg
        step = np.einsum("mij,mj->mi", np.linalg.pinv(jac), -res)
        big = np.max(np.abs(step), axis=1, keepdims=True)
        step = np.where(big > 10.0, step * 10.0 / np.maximum(big, 1e-300), step)
        theta[idx] = theta[idx] + step
    err = np.linalg.norm(forward_kinematics_m(p, theta) - target, axis=1)
    ok &= err < 1e-9
    theta = wrap_deg(theta)
    ok &= (theta[:, 2] > 0) == (elbow == "up")
    for i, (lo, hi) in enumerate(station.arm.joint_limits_deg):
        ok &= (lo <= theta[:, i]) & (theta[:, i] <= hi)
    theta[~ok] = np.nan
    return theta, ok
