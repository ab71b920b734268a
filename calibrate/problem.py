"""The identification problem in well-scaled units, as pure functions.

An optimiser works on ``x``: the free parameters in millimetres (lengths)
and degrees (angles), never metres: a cost of 1e-5 m^2 breaks tolerances.
The cost is the paper's Eq. 3, ``E = sum_k |target_k - tip_k|^2`` in mm^2.

Swarm evaluation
----------------
Each joint transform is affine in ``(cos phi_i, sin phi_i)`` of the
measured encoder angle ``phi_i = sign_i * (count_i + 1/2) * 360 / counts_per_turn``
(the zero offset rotates into the coefficients), so the tip is exactly

    tip(params, pose) = sum_b B[pose, b] * K[params, b, :]

with 27 pose basis terms ``B`` (products of ``1, cos phi_i, sin phi_i``)
and coefficients ``K`` depending on the parameters only.  A swarm of P
particles is then one (N, 27) x (27, 3P) matrix product: the same cost,
exactly, at a fraction of the price of chaining the DH transforms.  With
the Gram matrix ``G = B^T B`` and the residuals ``R0`` of a reference
parameter vector (coefficients ``K0``), the cost needs no pass over the
poses at all::

    E(K) = sum |B (K - K0) - R0|^2
         = tr(dK^T G dK) - 2 tr(dK^T B^T R0) + |R0|^2,   dK = K - K0

which :meth:`Problem.swarm_cost` evaluates for the whole swarm at once
(the reference keeps the cancellation harmless: tested against the direct
sum to 1e-9 relative).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from calibrate.kinematics import encoder_angles_deg
from calibrate.params import ALPHA, IS_ANGLE, N_PARAMS, ZERO, A, D
from calibrate.setups import SetupTerms

#: multiply a 15-vector in deg/m by this to get deg/mm
SCALE = np.where(IS_ANGLE, 1.0, 1000.0)


def pose_basis(counts: np.ndarray, signs, counts_per_turn: int) -> np.ndarray:
    """The (N, 27) basis of products of (1, cos phi_i, sin phi_i), joint 1 slowest."""
    return pose_basis_of_angles(encoder_angles_deg(counts, signs, counts_per_turn))


def pose_basis_of_angles(encoder_deg: np.ndarray) -> np.ndarray:
    """:func:`pose_basis` of the encoders' own angles (deg, (N, 3), zeros not applied)."""
    phi = np.deg2rad(np.asarray(encoder_deg, float))
    trig = np.stack([np.ones_like(phi), np.cos(phi), np.sin(phi)], axis=-1)  # (N,3,3)
    b = trig[:, 0, :, None, None] * trig[:, 1, None, :, None] * trig[:, 2, None, None, :]
    return b.reshape(len(phi), 27)


def _link_terms(alpha_rad, a_m, d_m, zero_rad):
    """(..., 3, 4, 4): the link transform's constant, cos-phi and sin-phi parts.

    The arguments may have any common shape (here (P, 3): every particle,
    joints 1..3 at once).
    """
    shape = np.shape(alpha_rad)
    ca, sa = np.cos(alpha_rad), np.sin(alpha_rad)
    cz, sz = np.cos(zero_rad), np.sin(zero_rad)
    out = np.zeros((3, 4, 4) + shape)  # built with the small axes first: fast writes
    # RotX(alpha) . TransX(a) . RotZ-part . TransZ(d), written out:
    # constant part: the z row/column of RotZ and the translation
    out[0, 0, 3] = a_m
    out[0, 1, 2] = -sa
    out[0, 1, 3] = -sa * d_m
    out[0, 2, 2] = ca
    out[0, 2, 3] = ca * d_m
    out[0, 3, 3] = 1.0
    # cos(phi) * [cz Mc + sz Ms] + sin(phi) * [-sz Mc + cz Ms]
    for k, c, s in ((1, cz, sz), (2, -sz, cz)):
        out[k, 0, 0], out[k, 0, 1] = c, -s
        out[k, 1, 0], out[k, 1, 1] = ca * s, ca * c
        out[k, 2, 0], out[k, 2, 1] = sa * s, sa * c
    return np.moveaxis(out, (0, 1, 2), (-3, -2, -1))


def tip_coefficients(params: np.ndarray) -> np.ndarray:
    """(P, 27, 3) coefficients ``K`` with ``tip = B @ K`` (metres)."""
    pr = np.atleast_2d(np.asarray(params, dtype=float))
    n = pr.shape[0]
    alpha = np.deg2rad(pr[:, ALPHA])
    a, d = pr[:, A], pr[:, D]
    links = np.ascontiguousarray(
        _link_terms(alpha[:, :3], a[:, :3], d[:, :3], np.deg2rad(pr[:, ZERO]))
    )  # (P, joint, 3, 4, 4)
    ca3, sa3 = np.cos(alpha[:, 3]), np.sin(alpha[:, 3])
    tip3 = np.stack([a[:, 3], -sa3 * d[:, 3], ca3 * d[:, 3], np.ones(n)], axis=-1)  # (P,4)
    # joint 3: (P,3w,4)
    q = links[:, 2].reshape(n, 12, 4) @ tip3[:, :, None]
    q = q.reshape(n, 3, 4)
    # joint 2: (P, v, i, w) -> (P, v, w, i)
    q = (links[:, 1].reshape(n, 12, 4) @ q.transpose(0, 2, 1)).reshape(n, 3, 4, 3)
    q = q.transpose(0, 1, 3, 2).reshape(n, 9, 4)
    # joint 1, first three rows only: (P, u, i, vw) -> (P, u, vw, i)
    q = (links[:, 0, :, :3, :].reshape(n, 9, 4) @ q.transpose(0, 2, 1)).reshape(n, 3, 3, 9)
    return q.transpose(0, 1, 3, 2).reshape(n, 27, 3)


@dataclass(frozen=True)
class Problem:
    """Data, noise model, prior and free parameters of one fit; every method is pure in ``x``.

    ``x`` holds the free parameters (``free_idx``) in deg and mm; the others
    stay at ``base`` (deg and m).

    The objective is ``|residuals(x)|^2``:

    * ``weights`` ``None`` (the paper's Eq. 3): the residuals are
      ``target - tip`` in mm and the cost is in mm^2;
    * ``weights`` (N, 3, 3) whitening matrices ``W_k`` (1/mm) with
      ``W_k^T W_k = Sigma_k^-1``: the residuals are ``W_k (target_k - tip_k)``,
      dimensionless, and the cost is a chi-squared;
    * ``prior_sigma`` (k,) (deg, mm): the rows ``(x - x_prior) / prior_sigma``
      are appended (a Gaussian prior centred on ``base``), making the
      minimum the maximum a posteriori estimate;
    * ``setups`` (:mod:`calibrate.setups`): the extra plate setups' placements, projected out
      of the data residuals (their best value at every ``x``): the residuals are the tip's
      against the holes where the placements put them.
    """

    counts: np.ndarray
    targets_m: np.ndarray
    base: np.ndarray
    free_idx: np.ndarray
    signs: tuple[int, int, int] = (1, 1, 1)
    counts_per_turn: int = 1024
    weights: np.ndarray | None = None
    prior_sigma: np.ndarray | None = None
    setups: SetupTerms | None = None  # the plate setups' placements (calibrate.setups): the one hook

    @property
    def n_poses(self) -> int:
        return int(self.counts.shape[0])

    @property
    def scale(self) -> np.ndarray:
        return SCALE[self.free_idx]

    @property
    def x_prior(self) -> np.ndarray:
        """Centre of the prior: the base parameters, scaled."""
        return self.x_of(self.base)

    def subset(self, rows: np.ndarray) -> Problem:
        """The same problem on a subset of the poses (cross-validation folds, a robust fit's
        inliers), its plate setups' placements with it."""
        return Problem(self.counts[rows], self.targets_m[rows], self.base, self.free_idx, self.signs,
                       self.counts_per_turn, None if self.weights is None else self.weights[rows],
                       self.prior_sigma, setups=None if self.setups is None else self.setups.subset(rows))

    def x_of(self, params15: np.ndarray) -> np.ndarray:
        """Scaled free parameters (deg, mm) of a 15-vector."""
        return np.asarray(params15, float)[self.free_idx] * self.scale

    def params_of(self, x: np.ndarray) -> np.ndarray:
        """15-vector(s) (deg, m) from scaled free parameters, shape (k,) or (P, k)."""
        x = np.asarray(x, dtype=float)
        out = np.broadcast_to(self.base, x.shape[:-1] + (N_PARAMS,)).copy()
        out[..., self.free_idx] = x / self.scale
        return out

    def residuals_mm(self, x: np.ndarray) -> np.ndarray:
        """(3N,) target - predicted tip, mm (unweighted, no prior).

        The tip is ``B(pose) K(params)`` (module docstring): one (N, 27) x
        (27, 3) product, the same as chaining the DH transforms.
        """
        tip = self._basis @ tip_coefficients(self.params_of(x))[0]
        r = (self.targets_m - tip) * 1000.0
        if self.setups is not None:  # against the holes where the placements put them
            r = self.setups.remove(r[:, :, None], self.weights)[:, :, 0]
        return r.ravel()

    def jacobian_mm(self, x: np.ndarray) -> np.ndarray:
        """(3N, k) d residuals_mm / d x.

        ``d tip / d x = B(pose) d K / d x``: the coefficients' derivatives
        (27 x 3 per parameter) are exact for the lengths (the tip is linear
        in them) and central differences of step 1e-4 deg for the angles
        (error below 1e-11 relative); one (N, 27) x (27, 3k) product then
        gives every pose's Jacobian (tested against the analytic
        :func:`calibrate.jacobian.tip_jacobian`).
        """
        x = np.asarray(x, dtype=float)
        k = len(self.free_idx)
        steps = np.where(self.scale == 1.0, 1e-4, 1.0)  # deg; mm (linear)
        probes = np.repeat(x[None, :], 2 * k, axis=0)
        probes[np.arange(k), np.arange(k)] += steps
        probes[k + np.arange(k), np.arange(k)] -= steps
        coef = tip_coefficients(self.params_of(probes))  # (2k, 27, 3) m
        dk = (coef[:k] - coef[k:]) / (2.0 * steps[:, None, None]) * 1000.0  # mm per unit of x
        jac = self._basis @ dk.transpose(1, 2, 0).reshape(27, 3 * k)  # (N, 3k)
        if self.setups is not None:  # the placements' best values move with x: projected out
            return -self.setups.remove(jac.reshape(-1, 3, k), self.weights).reshape(-1, k)
        return -jac.reshape(-1, k)

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """The objective's residuals: weighted tip residuals, then the prior rows."""
        r = self.residuals_mm(x)
        if self.weights is not None:
            r3 = r.reshape(-1, 3)
            w = self.weights
            r = (w[:, :, 0] * r3[:, 0, None] + w[:, :, 1] * r3[:, 1, None] + w[:, :, 2] * r3[:, 2, None]).ravel()
        if self.prior_sigma is not None:
            r = np.concatenate([r, (np.asarray(x, float) - self.x_prior) / self.prior_sigma])
        return r

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """d residuals / d x, (3N [+ k], k)."""
        jac = self.jacobian_mm(x)
        k = jac.shape[1]
        if self.weights is not None:
            j3 = jac.reshape(-1, 3, k)
            w = self.weights
            jac = (w[:, :, 0, None] * j3[:, None, 0] + w[:, :, 1, None] * j3[:, None, 1]
                   + w[:, :, 2, None] * j3[:, None, 2]).reshape(-1, k)
        if self.prior_sigma is not None:
            jac = np.vstack([jac, np.diag(1.0 / self.prior_sigma)])
        return jac

    def cost(self, x: np.ndarray) -> float:
        """The objective at one point: Eq. 3 in mm^2 unweighted, else chi-squared."""
        r = self.residuals(x)
        return float(r @ r)

    def prior_cost(self, xs: np.ndarray) -> np.ndarray:
        """The prior's share of the cost for a swarm (P, k) (0 without a prior)."""
        xs = np.atleast_2d(xs)
        if self.prior_sigma is None:
            return np.zeros(xs.shape[0])
        z = (xs - self.x_prior) / self.prior_sigma
        return np.sum(z * z, axis=1)

    @cached_property
    def _basis(self) -> np.ndarray:
        return pose_basis(self.counts, self.signs, self.counts_per_turn)

    def _gram_of(self, rows=None) -> tuple:
        """Quadratic form of the data cost in vec(K) over ``rows`` (all poses by default):
        ``(G (81, 81), h (81,), |R0|^2_M, K0)``."""
        basis = self._basis if rows is None else self._basis[rows]
        targets = self.targets_m if rows is None else self.targets_m[rows]
        k0 = tip_coefficients(self.base)[0] * 1000.0  # mm
        r0 = targets * 1000.0 - basis @ k0  # (N,3) mm
        if self.weights is None:
            gram = np.kron(basis.T @ basis, np.eye(3))  # (27*3, 27*3), index b*3 + i
            mr0 = r0
        else:
            w = self.weights if rows is None else self.weights[rows]
            m = np.einsum("nki,nkj->nij", w, w)  # Sigma^-1 (1/mm^2)
            gram = np.empty((27, 3, 27, 3))
            for i in range(3):
                for j in range(i, 3):
                    g = (basis * m[:, i, j, None]).T @ basis
                    gram[:, i, :, j] = g
                    gram[:, j, :, i] = g.T
            gram = gram.reshape(81, 81)
            mr0 = np.einsum("nij,nj->ni", m, r0)
        out = gram, (basis.T @ mr0).reshape(81), float(np.sum(r0 * mr0)), k0
        if self.setups is not None:  # the whole problem's only: without() refits a fold with placements
            return self.setups.downdate(out, basis, self.weights, r0)
        return out

    @cached_property
    def _gram(self) -> tuple:
        """Quadratic form of the data cost in vec(K) (swarms, Gauss-Newton, covariance)."""
        return self._gram_of()

    def without(self, rows: np.ndarray) -> Problem:
        """The problem without the poses ``rows`` (a cross-validation training set).

        Its Gram form is this one's minus that of ``rows``: no pass over the
        training poses is needed.
        """
        keep = np.ones(self.n_poses, dtype=bool)
        keep[np.asarray(rows)] = False
        sub = self.subset(keep)
        if self.setups is not None:  # the placements couple the poses: not a difference of two forms
            return sub
        gram, btr, r0sq, k0 = self._gram
        g_t, b_t, r_t, _ = self._gram_of(np.asarray(rows))
        sub.__dict__["_gram"] = (gram - g_t, btr - b_t, r0sq - r_t, k0)
        return sub

    def coefficient_jacobian(self, x: np.ndarray) -> np.ndarray:
        """(81, k) d vec(K) / d x, mm per unit of x (exact for the lengths,
        central differences of 1e-4 deg for the angles)."""
        x = np.asarray(x, dtype=float)
        k = len(self.free_idx)
        steps = np.where(self.scale == 1.0, 1e-4, 1.0)  # deg; mm (the tip is linear in lengths)
        probes = np.repeat(x[None, :], 2 * k, axis=0)
        probes[np.arange(k), np.arange(k)] += steps
        probes[k + np.arange(k), np.arange(k)] -= steps
        coef = tip_coefficients(self.params_of(probes))  # (2k, 27, 3) m
        dk = (coef[:k] - coef[k:]) / (2.0 * steps[:, None, None]) * 1000.0
        return dk.reshape(k, 81).T

    def normal_equations(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """``(J^T J, J^T r, |r|^2)`` of the objective at ``x``, from the Gram
        form (no pass over the poses): exactly what the stacked residuals
        and Jacobian give, prior rows included."""
        gram, btr, r0sq, k0 = self._gram
        x = np.asarray(x, dtype=float)
        dk = (tip_coefficients(self.params_of(x))[0] * 1000.0 - k0).reshape(81)
        d = self.coefficient_jacobian(x)
        gd = gram @ dk
        cost = max(float(dk @ gd - 2.0 * dk @ btr + r0sq), 0.0)
        jtj = d.T @ gram @ d
        jtr = -(d.T @ (btr - gd))  # residuals are target - tip: d r / d x = -W B D
        if self.prior_sigma is not None:
            z = (x - self.x_prior) / self.prior_sigma
            jtj = jtj + np.diag(1.0 / self.prior_sigma**2)
            jtr = jtr + z / self.prior_sigma
            cost += float(z @ z)
        return jtj, jtr, cost

    def swarm_cost(self, xs: np.ndarray) -> np.ndarray:
        """The objective for a whole swarm ``xs`` (P, k) in one vectorised call.

        Uses the Gram form of the module docstring (with the weights inside
        the Gram matrix): cost independent of N.
        """
        gram, btr, r0sq, k0 = self._gram
        xs = np.atleast_2d(xs)
        dk = (tip_coefficients(self.params_of(xs)) * 1000.0 - k0).reshape(xs.shape[0], 81)
        quad = np.einsum("pa,pa->p", dk @ gram, dk)
        lin = dk @ btr
        return np.maximum(quad - 2.0 * lin + r0sq, 0.0) + self.prior_cost(xs)

    def swarm_cost_direct(self, xs: np.ndarray) -> np.ndarray:
        """The objective for a swarm by the direct sum over poses (reference)."""
        xs = np.atleast_2d(xs)
        coef = tip_coefficients(self.params_of(xs))  # (P,27,3)
        p = coef.shape[0]
        tips = self._basis @ coef.transpose(1, 0, 2).reshape(27, 3 * p)  # (N, 3P)
        res = (tips.reshape(-1, p, 3) - self.targets_m[:, None, :]) * 1000.0
        if self.setups is not None:  # each particle's best placement projected out
            res = -self.setups.remove(-res.transpose(0, 2, 1), self.weights).transpose(0, 2, 1)
        if self.weights is not None:
            res = np.einsum("nij,npj->npi", self.weights, res)
        return np.einsum("npj,npj->p", res, res) + self.prior_cost(xs)
