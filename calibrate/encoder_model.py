"""The encoders' own angle error as harmonics of their angle: a block of parameters beside the 15.

An AS5040 reads its shaft with a fixed error, a function of its own angle
(its integral non-linearity: an eccentric or tilted magnet); the datasheet
bounds it by +-0.5 deg for a centred magnet.  Its first two harmonics are
what an eccentric (first) or tilted (second) magnet leaves.  With them the
joint angle is::

    theta_i = wrap(zero_i + e_i + sum_h (c_ih cos(h e_i) + s_ih sin(h e_i)))

``e_i = sign_i (count_i + 1/2) 360 / counts_per_turn`` the encoder's own
angle (:func:`calibrate.kinematics.encoder_angles_deg`), ``h`` 1 or 2, the
coefficients in degrees.  A *term* is one (joint, harmonic) pair and carries
two coefficients (its cos and its sin); a fit carries only the terms its
poses can hold (:mod:`calibrate.encoder_select` chooses them).

* :class:`EncoderTerms`: the fitted terms, their coefficients and their
  covariance (with the 15 parameters'), the record the calibration stores
  and :class:`calibrate.arm.ArmModel` applies to every reading;
* :class:`EncoderProblem`: :class:`calibrate.problem.Problem` with the
  terms' coefficients appended to ``x`` (deg), their prior rows and their
  Jacobian columns: the one hook into the fit's parameter vector.

Pure numpy.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from calibrate.errors import InputError
from calibrate.jacobian import joint_space_jacobian
from calibrate.kinematics import encoder_angles_deg, int3, wrap_deg
from calibrate.params import N_PARAMS, ZERO
from calibrate.problem import SCALE, Problem, pose_basis_of_angles, tip_coefficients

#: every term a fit may carry: (joint 1..3, harmonic 1..2)
CANDIDATES: tuple[tuple[int, int], ...] = tuple((j, h) for j in (1, 2, 3) for h in (1, 2))
#: the prior's standard deviation of each coefficient (deg): the AS5040 datasheet bounds the
#: INL of a centred magnet by 0.5 deg, the amplitude ``sqrt(c^2 + s^2)`` of one harmonic; a
#: coefficient of sigma 0.35 deg puts an amplitude of 0.5 deg at 1.43 sigma of its Rayleigh amplitude (its 64th percentile)
PRIOR_SIGMA_DEG = 0.35

Term = tuple[int, int]


def _check_terms(terms: Sequence[Sequence[int]]) -> tuple[Term, ...]:
    out = tuple((int(t[0]), int(t[1])) for t in terms)
    bad = [t for t in out if t not in CANDIDATES]
    if bad or len(set(out)) != len(out):
        raise InputError(f"encoder terms must be distinct (joint 1-3, harmonic 1-2) pairs; got {list(out)}")
    return out


def term_name(term: Term) -> str:
    """``joint 3, first harmonic``: the words the goodness-of-fit's encoder finding uses too."""
    return f"joint {term[0]}, {'first' if term[1] == 1 else 'second'} harmonic"


def harmonic_basis(encoder_deg: np.ndarray, terms: Sequence[Term]) -> np.ndarray:
    """(N, 2m) each coefficient's factor at the encoders' own angles ``encoder_deg`` (N, 3):
    ``cos(h e_j), sin(h e_j)`` of each term in order."""
    e = np.deg2rad(np.asarray(encoder_deg, float).reshape(-1, 3))
    cols = []
    for joint, h in terms:
        cols += [np.cos(h * e[:, joint - 1]), np.sin(h * e[:, joint - 1])]
    return np.column_stack(cols) if cols else np.zeros((len(e), 0))


def coefficient_joints(terms: Sequence[Term]) -> np.ndarray:
    """(2m,) the joint (0..2) each coefficient corrects."""
    return np.array([j - 1 for j, _ in terms for _ in (0, 1)], dtype=int)


def correction_deg(encoder_deg: np.ndarray, terms: Sequence[Term], coefficients_deg: np.ndarray) -> np.ndarray:
    """(N, 3) the angle each joint's terms add (deg) at the encoders' own angles (N, 3)."""
    basis = harmonic_basis(encoder_deg, terms)
    out = np.zeros((basis.shape[0], 3))
    coef = np.asarray(coefficients_deg, float)
    for k, j in enumerate(coefficient_joints(terms)):
        out[:, j] += basis[:, k] * coef[..., k]
    return out


def _frozen(a, shape: tuple[int, ...]) -> np.ndarray:
    out = np.array(a, dtype=float).reshape(shape)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class EncoderTerms:
    """The encoder terms of a calibration: which, their coefficients (deg, cos then sin per
    term), their covariance (deg^2) and their cross-covariance with the 15 parameters (15, 2m;
    deg times deg or m), so that a tip's uncertainty carries both."""

    terms: tuple[Term, ...] = ()
    coefficients_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    covariance_deg2: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    cross_covariance: np.ndarray = field(default_factory=lambda: np.zeros((N_PARAMS, 0)))
    signs: tuple[int, int, int] = (1, 1, 1)  # the encoders' mounting: only the words' phases need it

    def __post_init__(self) -> None:
        terms = _check_terms(self.terms)
        object.__setattr__(self, "signs", int3(self.signs))
        m = 2 * len(terms)
        object.__setattr__(self, "terms", terms)
        object.__setattr__(self, "coefficients_deg", _frozen(self.coefficients_deg, (m,)))
        cov = np.asarray(self.covariance_deg2, float)
        object.__setattr__(self, "covariance_deg2", _frozen(cov if cov.size else np.zeros((m, m)), (m, m)))
        cross = np.asarray(self.cross_covariance, float)
        object.__setattr__(self, "cross_covariance",
                           _frozen(cross if cross.size else np.zeros((N_PARAMS, m)), (N_PARAMS, m)))

    @property
    def n_coefficients(self) -> int:
        return 2 * len(self.terms)

    def correction_deg(self, encoder_deg: np.ndarray) -> np.ndarray:
        """(N, 3) what the terms add to each joint angle (deg) at the encoders' own angles."""
        return correction_deg(encoder_deg, self.terms, self.coefficients_deg)

    def amplitude_phase_deg(self) -> list[tuple[float, float]]:
        """Each term as the encoder's own reading error ``amplitude sin(h phi + phase)`` (deg), ``phi``
        the encoder's angle (``e = sign phi``): the correction is minus that error, the convention of
        :class:`calibrate.simulate.EncoderHarmonics` and of the targeted test's estimate."""
        out = []
        for (joint, _), (c, s) in zip(self.terms, self.coefficients_deg.reshape(-1, 2)):
            sign = self.signs[joint - 1]
            out.append((float(np.hypot(c, s)), float(np.rad2deg(np.arctan2(-sign * c, -s)) % 360.0)))
        return out

    def amplitude_std_deg(self) -> list[float]:
        """Each term's amplitude's standard deviation (deg), to first order."""
        out = []
        for k, (amp, _) in enumerate(self.amplitude_phase_deg()):
            c = self.coefficients_deg[2 * k: 2 * k + 2]
            cov = self.covariance_deg2[2 * k: 2 * k + 2, 2 * k: 2 * k + 2]
            g = c / amp if amp > 0 else np.array([1.0, 0.0])
            out.append(float(np.sqrt(max(g @ cov @ g, 0.0))))
        return out

    def joint_covariance(self, covariance15: np.ndarray) -> np.ndarray:
        """(15 + 2m, 15 + 2m): the 15 parameters' covariance and the terms' together."""
        m = self.n_coefficients
        out = np.zeros((N_PARAMS + m, N_PARAMS + m))
        out[:N_PARAMS, :N_PARAMS] = covariance15
        out[:N_PARAMS, N_PARAMS:] = self.cross_covariance
        out[N_PARAMS:, :N_PARAMS] = self.cross_covariance.T
        out[N_PARAMS:, N_PARAMS:] = self.covariance_deg2
        return out

    def describe(self) -> str:
        """The terms in words, for the report's notes."""
        parts = [f"{term_name(t)} {a:.3f} ± {s:.3f}° at phase {p:.0f}°"
                 for t, (a, p), s in zip(self.terms, self.amplitude_phase_deg(), self.amplitude_std_deg())]
        return "encoder error modelled: " + "; ".join(parts)

    def to_dict(self) -> dict:
        return {"terms": [list(t) for t in self.terms],
                "coefficients_deg": [float(v) for v in self.coefficients_deg],
                "covariance_deg2": [[float(v) for v in row] for row in self.covariance_deg2],
                "cross_covariance": [[float(v) for v in row] for row in self.cross_covariance],
                "signs": list(self.signs), "amplitude_phase_deg": [list(ap) for ap in self.amplitude_phase_deg()]}

    @classmethod
    def from_dict(cls, d: Mapping) -> EncoderTerms:
        """The terms from :meth:`to_dict` (a stored calibration's record); an InputError names
        what does not fit."""
        try:
            return cls(tuple((int(t[0]), int(t[1])) for t in d["terms"]), np.asarray(d["coefficients_deg"], float),
                       np.asarray(d.get("covariance_deg2") or (), float), np.asarray(d.get("cross_covariance") or (), float),
                       int3(d.get("signs") or (1, 1, 1)))
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"the calibration's encoder terms cannot be read: {err}") from err


def terms_jacobian(params15: np.ndarray, angles_deg: np.ndarray, encoder_deg: np.ndarray,
                   terms: Sequence[Term], jac15: np.ndarray | None = None) -> np.ndarray:
    """(N, 3, 2m) d tip / d coefficient (m per deg) at the joint angles ``angles_deg`` (N, 3):
    the joint's own column ``d tip / d theta_j`` times the coefficient's factor."""
    jac = joint_space_jacobian(params15, angles_deg) if jac15 is None else jac15
    basis = harmonic_basis(encoder_deg, terms)
    joints = coefficient_joints(terms)
    return jac[:, :, ZERO][:, :, joints] * basis[:, None, :]


def with_terms(params15: np.ndarray, angles_deg: np.ndarray, jac15: np.ndarray, covariance15: np.ndarray,
               encoder: EncoderTerms | None) -> tuple[np.ndarray, np.ndarray]:
    """``(J, C)`` at joint angles (N, 3) of the model's own readings: the 15 parameters' Jacobian
    ``jac15`` and covariance, with the encoder terms' columns and covariance appended (as they
    are without terms)."""
    if encoder is None or not encoder.terms:
        return jac15, np.asarray(covariance15, float)
    enc = wrap_deg(np.asarray(angles_deg, float) - np.asarray(params15, float)[ZERO])  # each encoder's own angle
    jac = np.concatenate([jac15, terms_jacobian(params15, angles_deg, enc, encoder.terms, jac15)], axis=2)
    return jac, encoder.joint_covariance(covariance15)


@dataclass(frozen=True)
class EncoderProblem(Problem):
    """A :class:`calibrate.problem.Problem` whose ``x`` ends with the coefficients of ``terms``
    (deg; prior :data:`PRIOR_SIGMA_DEG` each, centred on 0).  ``prior_sigma`` (when given) is the
    kinematic parameters' only; the terms' rows are appended here.  Without terms it is the base
    problem exactly."""

    terms: tuple[Term, ...] = ()

    @property
    def n_kinematic(self) -> int:
        return len(self.free_idx)

    @property
    def n_coefficients(self) -> int:
        return 2 * len(self.terms)

    @property
    def full_prior_sigma(self) -> np.ndarray | None:
        if self.prior_sigma is None:
            return None
        return np.concatenate([self.prior_sigma, np.full(self.n_coefficients, PRIOR_SIGMA_DEG)])

    @classmethod
    def of(cls, problem: Problem, terms: Sequence[Term] = ()) -> EncoderProblem:
        """``problem`` (every field of it, whatever hooks it carries) with ``terms``."""
        return cls(**{f.name: getattr(problem, f.name) for f in fields(Problem)}, terms=tuple(terms))

    def with_terms(self, terms: Sequence[Term]) -> EncoderProblem:
        return dataclasses.replace(self, terms=tuple(terms))

    def subset(self, rows: np.ndarray) -> EncoderProblem:
        return EncoderProblem.of(super().subset(rows), self.terms)

    def without(self, rows: np.ndarray) -> Problem:
        if not self.terms:
            return super().without(rows)
        keep = np.ones(self.n_poses, dtype=bool)
        keep[np.asarray(rows)] = False
        return self.subset(keep)

    def x_of(self, params15: np.ndarray) -> np.ndarray:
        """The scaled free parameters of a 15-vector, with every coefficient 0."""
        return np.concatenate([super().x_of(params15), np.zeros(self.n_coefficients)])

    def params_of(self, x: np.ndarray) -> np.ndarray:
        return super().params_of(np.asarray(x, float)[..., : self.n_kinematic])

    def coefficients_of(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, float)[..., self.n_kinematic:]

    def encoder_deg(self) -> np.ndarray:
        return encoder_angles_deg(self.counts, self.signs, self.counts_per_turn)

    def angles_deg(self, x: np.ndarray) -> np.ndarray:
        """(N, 3) the joint angles (deg, wrapped) at ``x``: zeros, encoder angles and terms."""
        enc = self.encoder_deg()
        zeros = self.params_of(x)[ZERO]
        return wrap_deg(zeros + enc + correction_deg(enc, self.terms, self.coefficients_of(x)))

    def _corrected_basis(self, x: np.ndarray) -> np.ndarray:
        enc = self.encoder_deg()
        return pose_basis_of_angles(enc + correction_deg(enc, self.terms, self.coefficients_of(x)))

    def residuals_mm(self, x: np.ndarray) -> np.ndarray:
        if not self.terms:
            return super().residuals_mm(x)
        tip = self._corrected_basis(x) @ tip_coefficients(self.params_of(x))[0]
        return self._hooked((self.targets_m - tip)[:, :, None] * 1000.0)[:, :, 0].ravel()

    def jacobian_mm(self, x: np.ndarray) -> np.ndarray:
        if not self.terms:
            return super().jacobian_mm(x)
        x = np.asarray(x, float)
        k = self.n_kinematic
        dk = self.coefficient_jacobian(x[:k]) if k else np.zeros((81, 0))  # (81, k) mm per unit of x
        basis = self._corrected_basis(x)
        kin = np.einsum("nb,bik->nik", basis, dk.reshape(27, 3, k))
        params = self.params_of(x)
        enc = self.encoder_deg()
        terms = terms_jacobian(params, self.angles_deg(x), enc, self.terms) * 1000.0  # mm per deg
        return -self._hooked(np.concatenate([kin, terms], axis=2)).reshape(-1, k + self.n_coefficients)

    def _hooked(self, r3: np.ndarray) -> np.ndarray:
        """(N, 3, m) data residuals or Jacobian columns with what the base problem's other hooks
        take out of them (a plate setups' hook, ``setups.remove``, where the problem has one)."""
        setups = getattr(self, "setups", None)
        return r3 if setups is None else setups.remove(r3, self.weights)

    def residuals(self, x: np.ndarray) -> np.ndarray:
        if not self.terms:
            return super().residuals(x)
        r = self._weighted(self.residuals_mm(x))
        sigma = self.full_prior_sigma
        if sigma is not None:
            r = np.concatenate([r, (np.asarray(x, float) - self.x_prior) / sigma])
        return r

    def _weighted(self, r: np.ndarray) -> np.ndarray:
        if self.weights is None:
            return r
        return np.einsum("nij,nj->ni", self.weights, r.reshape(-1, 3)).ravel()

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        if not self.terms:
            return super().jacobian(x)
        jac = self.jacobian_mm(x)
        n = jac.shape[1]
        if self.weights is not None:
            jac = np.einsum("nij,njk->nik", self.weights, jac.reshape(-1, 3, n)).reshape(-1, n)
        sigma = self.full_prior_sigma
        if sigma is not None:
            jac = np.vstack([jac, np.diag(1.0 / sigma)])
        return jac

    def prior_cost(self, xs: np.ndarray) -> np.ndarray:
        if not self.terms:
            return super().prior_cost(xs)
        xs = np.atleast_2d(xs)
        sigma = self.full_prior_sigma
        if sigma is None:
            return np.zeros(xs.shape[0])
        z = (xs - self.x_prior) / sigma
        return np.sum(z * z, axis=1)

    def normal_equations(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """``(J^T J, J^T r, |r|^2)`` from the stacked residuals (the terms move the pose basis:
        no Gram form)."""
        if not self.terms:
            return super().normal_equations(x)
        r = self.residuals(x)
        jac = self.jacobian(x)
        return jac.T @ jac, jac.T @ r, float(r @ r)

    def swarm_cost(self, xs: np.ndarray) -> np.ndarray:
        if not self.terms:
            return super().swarm_cost(xs)
        return np.array([self.cost(x) for x in np.atleast_2d(xs)])

    def terms_at(self, x: np.ndarray) -> EncoderTerms | None:
        """The terms' coefficients at ``x`` as the arm applies them (no covariance), or None without terms."""
        return EncoderTerms(self.terms, self.coefficients_of(x), signs=self.signs) if self.terms else None

    def encoder_terms(self, x: np.ndarray, cov_x: np.ndarray) -> EncoderTerms:
        """The fitted terms at ``x`` with their covariance from ``cov_x`` (x units, (k + 2m)^2)."""
        k, idx = self.n_kinematic, self.free_idx
        cross = np.zeros((N_PARAMS, self.n_coefficients))
        cross[idx] = cov_x[:k, k:] / SCALE[idx][:, None]
        return EncoderTerms(self.terms, self.coefficients_of(x), cov_x[k:, k:], cross, self.signs)

