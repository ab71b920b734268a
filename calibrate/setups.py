"""The plate's setups of one fit: each extra setup's placement as nuisance parameters.

A session records the plate setup it was captured on (``[station.plate] setup``, raised by one
at every re-clamp).  Of the setups among the fitted poses the earliest (lowest number) is the
*reference*: the calibration's frame is the plate as it was clamped then (a pose whose session
recorded no setup belongs to it).  Every other setup's holes sit where its placement puts them,
relative to the reference: shifted by (x, y, z) mm and turned about the plate's normal through
its centre by a rotation (deg), four terms,

    hole_real = hole_tagged + (dx, dy, dz) + rotation * e_z x (hole_tagged - centre)

(the rotation to first order: 0.2° leaves 2 µm at 300 mm from the centre).  The placement
belongs to the plate, not the arm: measuring (tip coordinates) never uses it.

**Carried when identifiable.**  An extra setup's placement is carried when the poses determine
it (:func:`plan_setups`): the setup has at least :data:`MIN_SETUP_POSES` poses at
:data:`MIN_SETUP_HOLES` or more distinct holes, and the information test holds: the standard
error of each term, with the arm's parameters free at the same time (the Schur complement of
the fit's whitened information, prior rows included), is at most a third of the re-clamp a lab
makes by hand (:data:`RECLAMP_SHIFT_MM`, :data:`RECLAMP_ROTATION_DEG`: 1 mm, 0.2°), which is then
determined to three standard errors.  A setup that fails it is not carried, and a move of its plate is left to
the targeted plate test of :mod:`calibrate.systematic` (cause ``plate_moved``: not promoted).

**Variable projection.**  The placement is linear in its terms, so for any arm parameters its
best value is a linear least-squares solution, and the fit minimises the residuals with it
projected out: ``r = P W (target - tip)``, ``P`` the projector orthogonal to the whitened
placement columns ``W D``.  :class:`SetupTerms` is the whole hook into
:class:`calibrate.problem.Problem`: the residuals, the Jacobian and the Gram form of the swarms
and Gauss-Newton are those of the projected problem (the Gram form downdated by the placement's
block, :meth:`SetupTerms.downdate`), so every solver fits the placement without a parameter of
its own, and the arm's covariance from the projected normal equations is the marginal one: the
placement's uncertainty is in every standard error and in the k = 2 bound.  Pure numpy.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

#: the four terms of a placement, in column order
PLACEMENT_TERMS = ("x_mm", "y_mm", "z_mm", "rotation_deg")
#: fewest poses of a setup whose placement is carried (the promotion's comparison setup by setup
#: uses the same number)
MIN_SETUP_POSES = 10
#: ... at this many distinct holes or more (a turn needs holes apart)
MIN_SETUP_HOLES = 3
#: the re-clamp a lab makes by hand, the size the station must model: 1 mm in the plate's plane and
#: 0.2° about its normal
RECLAMP_SHIFT_MM = 1.0
RECLAMP_ROTATION_DEG = 0.2
#: largest standard error of a carried placement's shift (mm) and turn (deg): a third of that
#: re-clamp, which is then determined to three standard errors
MAX_SHIFT_SIGMA_MM = RECLAMP_SHIFT_MM / 3.0
MAX_ROTATION_SIGMA_DEG = RECLAMP_ROTATION_DEG / 3.0


def placement_columns_mm(targets_mm: np.ndarray, centre_mm: tuple[float, float]) -> np.ndarray:
    """(N, 3, 4) the displacement of each hole (mm) per mm of x, y, z and per degree of turn
    about the plate's normal through its centre (x, y)."""
    t = np.asarray(targets_mm, float).reshape(-1, 3)
    n = len(t)
    turn = np.column_stack([-(t[:, 1] - centre_mm[1]), t[:, 0] - centre_mm[0], np.zeros(n)]) * np.deg2rad(1.0)
    return np.concatenate([np.broadcast_to(np.eye(3), (n, 3, 3)), turn[:, :, None]], axis=2)


def _whiten(weights: np.ndarray | None, d: np.ndarray) -> np.ndarray:
    """``W_n d_n`` for displacements ``d`` (N, 3, m): (N, 3, m); ``weights`` None: unweighted."""
    return d if weights is None else np.einsum("nij,njm->nim", weights, d)


@dataclass(frozen=True)
class SetupTerms:
    """The carried placements of one fit: the hook of :class:`calibrate.problem.Problem`.

    ``columns_mm`` (N, 3, 4 S) is each pose's displacement per unit of each carried term (zero
    on the poses of other setups), ``setups`` the S carried setups in column order.
    """

    columns_mm: np.ndarray
    setups: tuple[int, ...]

    @property
    def n_terms(self) -> int:
        return int(self.columns_mm.shape[2])

    def subset(self, rows) -> SetupTerms:
        """The same terms on the poses ``rows`` (an index or a boolean mask)."""
        return SetupTerms(self.columns_mm[rows], self.setups)

    def whitened(self, weights: np.ndarray | None) -> np.ndarray:
        """(3N, 4 S) the whitened columns ``W D`` (rows as the residuals')."""
        return _whiten(weights, self.columns_mm).reshape(-1, self.n_terms)

    def _basis(self, weights: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(orthonormal basis (3N, r) of the whitened columns, their QR's R and column mask)."""
        cols = self.whitened(weights)
        norms = np.linalg.norm(cols, axis=0)
        keep = norms > 0  # a fold may hold no pose of a setup
        q, r = np.linalg.qr(cols[:, keep])
        return q, r, keep

    def placement(self, r_mm: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
        """(4 S,) the best placement for residuals ``r_mm`` (N, 3) target - tip in mm (the
        whitened least-squares solution; 0 for a term no pose carries).  The tip sits in the
        hole where the placement ``s`` puts it, ``target + D s``, so ``r = -D s``."""
        q, r, keep = self._basis(weights)
        rw = _whiten(weights, np.asarray(r_mm, float).reshape(-1, 3, 1)).reshape(-1)
        out = np.zeros(self.n_terms)
        out[keep] = -np.linalg.lstsq(r, q.T @ rw, rcond=None)[0]
        return out

    def displacement_mm(self, placement: np.ndarray) -> np.ndarray:
        """(N, 3) where the placement puts each pose's hole against its tag, mm."""
        return self.columns_mm @ np.asarray(placement, float)

    def remove(self, r_mm: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
        """Residuals (N, 3, k) mm less their best placement, each column alone: the tip's
        residuals against the holes where the placement puts them."""
        r = np.asarray(r_mm, float)
        q, _, _ = self._basis(weights)
        rw = _whiten(weights, r).reshape(q.shape[0], -1)
        fitted_w = (q @ (q.T @ rw)).reshape(r.shape)
        # back to mm: W^-1 of the fitted whitened part
        fitted = fitted_w if weights is None else np.linalg.solve(weights, fitted_w)
        return r - fitted

    def downdate(self, gram: tuple, basis: np.ndarray, weights: np.ndarray | None, r0_mm: np.ndarray) -> tuple:
        """The Gram form ``(G, h, |R0|^2, K0)`` of the projected cost, from the plain one.

        With ``X`` the whitened (3N, 81) map from vec(K) to the residuals and ``Q`` the basis of
        the whitened placement columns: ``G - (Q^T X)^T (Q^T X)``, ``h - (Q^T X)^T Q^T W R0``,
        ``|R0|^2 - |Q^T W R0|^2``; no (3N, 81) matrix is formed."""
        g, h, r0sq, k0 = gram
        q, _, _ = self._basis(weights)
        q3 = q.reshape(-1, 3, q.shape[1])  # (N, 3, r)
        qw = q3 if weights is None else np.einsum("nim,nij->njm", q3, weights)  # W^T Q per pose
        c = np.einsum("njm,nb->mbj", qw, basis).reshape(q.shape[1], 81)
        qr0 = np.einsum("njm,nj->m", qw, r0_mm)
        return g - c.T @ c, h - c.T @ qr0, r0sq - float(qr0 @ qr0), k0


@dataclass(frozen=True)
class SetupPlan:
    """One extra setup of a fit: its poses, how well they determine its placement, and whether it
    is carried (``sigma``: the four terms' standard errors, mm and deg; ``why``: in words)."""

    setup: int
    n_poses: int
    n_holes: int
    sigma: tuple[float, float, float, float]
    carried: bool
    why: str

    def to_dict(self) -> dict:
        return {"setup": self.setup, "n_poses": self.n_poses, "n_holes": self.n_holes,
                "sigma": list(self.sigma), "carried": self.carried, "why": self.why}


@dataclass(frozen=True)
class SetupFacts:
    """What :func:`plan_setups` needs of the poses: each pose's recorded setup (None: not
    recorded), its hole label, its target (N, 3) mm, the plate's centre (x, y) mm, and the
    fit's whitening matrices (N, 3, 3; None: unweighted)."""

    setups: Sequence[int | None]
    holes: Sequence[str | None]
    targets_mm: np.ndarray
    centre_mm: tuple[float, float]
    weights: np.ndarray | None


def setup_index(setups: Sequence[int | None]) -> tuple[int | None, np.ndarray]:
    """(the reference setup, each pose's setup with None as the reference's): None, all -1, when
    no setup is recorded."""
    recorded = sorted({int(s) for s in setups if s is not None})
    if not recorded:
        return None, np.full(len(setups), -1)
    return recorded[0], np.array([recorded[0] if s is None else int(s) for s in setups])


def _placement_sigma(arm_jac_w: np.ndarray, prior_info: np.ndarray, cols_w: np.ndarray) -> np.ndarray:
    """Standard errors (4,) of one setup's placement with the arm's parameters free: the
    Schur complement of the whitened information ``[J D]^T [J D]`` (prior on the arm's block)."""
    jj = arm_jac_w.T @ arm_jac_w + prior_info
    jd = arm_jac_w.T @ cols_w
    schur = cols_w.T @ cols_w - jd.T @ np.linalg.lstsq(jj, jd, rcond=None)[0]
    vals = np.linalg.eigvalsh(0.5 * (schur + schur.T))
    if vals[0] <= 1e-12 * max(float(vals[-1]), 1e-300):
        return np.full(4, np.inf)
    return np.sqrt(np.maximum(np.diag(np.linalg.inv(schur)), 0.0))


def plan_setups(facts: SetupFacts, arm_jac_mm: np.ndarray,
                prior_sigma: np.ndarray | None) -> tuple[SetupTerms | None, tuple[SetupPlan, ...]]:
    """Which extra setups' placements the fit carries (module docstring), and why each is or is not.

    ``arm_jac_mm`` (3N, k) is d (target - tip) / d x of the arm's free parameters (mm per unit of
    x), ``prior_sigma`` their prior's standard deviations (None: no prior)."""
    reference, index = setup_index(facts.setups)
    extra = sorted({int(s) for s in index if s != reference}) if reference is not None else []
    if not extra:
        return None, ()
    d = placement_columns_mm(facts.targets_mm, facts.centre_mm)
    k = arm_jac_mm.shape[1]
    jw = _whiten(facts.weights, arm_jac_mm.reshape(-1, 3, k)).reshape(-1, k)
    prior_info = np.zeros((k, k)) if prior_sigma is None else np.diag(1.0 / np.asarray(prior_sigma, float) ** 2)
    plans, carried = [], []
    for setup in extra:
        rows = index == setup
        n_holes = len({h for h, on in zip(facts.holes, rows) if on and h is not None}) or int(rows.sum())
        cols = np.where(rows[:, None, None], d, 0.0)
        sx, sy, sz, sr = (float(v) for v in _placement_sigma(jw, prior_info,
                                                             _whiten(facts.weights, cols).reshape(-1, 4)))
        sigma = (sx, sy, sz, sr)
        plan = _judged(setup, int(rows.sum()), n_holes, sigma, reference)
        plans.append(plan)
        if plan.carried:
            carried.append((setup, cols))
    if not carried:
        return None, tuple(plans)
    return (SetupTerms(np.concatenate([c for _, c in carried], axis=2), tuple(s for s, _ in carried)),
            tuple(plans))


def _judged(setup: int, n_poses: int, n_holes: int, sigma: tuple[float, float, float, float],
            reference: int | None) -> SetupPlan:
    """The rule of the module docstring for one setup, in words."""
    shift, turn = max(sigma[:3]), sigma[3]
    worst = f"standard errors {shift:.3f} mm and {turn:.4f}° with the arm's parameters free"
    if n_poses < MIN_SETUP_POSES or n_holes < MIN_SETUP_HOLES:
        why = (f"setup {setup}: {n_poses} poses at {n_holes} holes, fewer than the {MIN_SETUP_POSES} poses at "
               f"{MIN_SETUP_HOLES} holes its placement needs; not carried (a move of it is the plate test's)")
        return SetupPlan(setup, n_poses, n_holes, sigma, False, why)
    if shift > MAX_SHIFT_SIGMA_MM or turn > MAX_ROTATION_SIGMA_DEG:
        why = (f"setup {setup}: its poses leave its placement undetermined ({worst}; at most "
               f"{MAX_SHIFT_SIGMA_MM:.2f} mm and {MAX_ROTATION_SIGMA_DEG:.3f}° carried); not carried (a move of "
               "it is the plate test's)")
        return SetupPlan(setup, n_poses, n_holes, sigma, False, why)
    why = (f"setup {setup}: its placement against setup {reference}'s is fitted from its {n_poses} poses "
           f"({worst})")
    return SetupPlan(setup, n_poses, n_holes, sigma, True, why)


@dataclass(frozen=True)
class Placement:
    """A carried setup's estimated placement against the reference: x, y, z (mm), the turn about
    the plate's normal (deg), their standard errors, and how many poses it rests on."""

    setup: int
    reference: int
    terms: tuple[float, float, float, float]
    std: tuple[float, float, float, float]
    n_poses: int

    def words(self) -> str:
        dx, dy, dz, rot = self.terms
        sx, sy, sz, sr = self.std
        return (f"setup {self.setup} ({self.n_poses} poses): the plate {dx:+.2f} ± {sx:.2f} mm in x, "
                f"{dy:+.2f} ± {sy:.2f} mm in y, {dz:+.2f} ± {sz:.2f} mm in height and turned {rot:+.3f} ± "
                f"{sr:.3f}° about its normal from setup {self.reference}'s (1 σ; fitted beside the arm, "
                "never used to measure)")

    @classmethod
    def of_dict(cls, d: dict) -> Placement:
        """From :meth:`to_dict` (a stored calibration's record; a missing figure NaN)."""
        def num(key: str) -> float:
            return float("nan") if d.get(key) is None else float(d[key])

        terms = tuple(num(n) for n in PLACEMENT_TERMS)
        std = tuple(num(f"{n}_std") for n in PLACEMENT_TERMS)
        return cls(int(d["setup"]), int(d["reference"]), terms, std, int(d.get("n_poses", 0)))  # type: ignore[arg-type]

    def to_dict(self) -> dict:
        return {"setup": self.setup, "reference": self.reference, "n_poses": self.n_poses,
                **{name: float(v) for name, v in zip(PLACEMENT_TERMS, self.terms)},
                **{f"{name}_std": float(v) for name, v in zip(PLACEMENT_TERMS, self.std)}}


def placements(terms: SetupTerms, values: np.ndarray, covariance: np.ndarray,
               setups: Sequence[int | None]) -> tuple[Placement, ...]:
    """The carried placements as records: ``values`` (4 S,) and their covariance (4 S, 4 S)."""
    reference, index = setup_index(setups)
    std = np.sqrt(np.maximum(np.diag(covariance), 0.0))
    out = []
    for i, setup in enumerate(terms.setups):
        part = slice(4 * i, 4 * i + 4)
        out.append(Placement(setup, int(reference or setup), tuple(float(v) for v in values[part]),  # type: ignore[arg-type]
                             tuple(float(v) for v in std[part]), int(np.sum(index == setup))))  # type: ignore[arg-type]
    return tuple(out)


class FittedProblem(Protocol):
    """What the placements need of :class:`calibrate.problem.Problem` (a dataclass: the problem
    without its placements is ``dataclasses.replace(problem, setups=None)``)."""

    __dataclass_fields__: ClassVar[dict]

    @property
    def setups(self) -> SetupTerms | None: ...

    @property
    def weights(self) -> np.ndarray | None: ...

    @property
    def targets_m(self) -> np.ndarray: ...

    def residuals_mm(self, x: np.ndarray) -> np.ndarray: ...

    def jacobian_mm(self, x: np.ndarray) -> np.ndarray: ...


def fitted_placements(problem: FittedProblem, x: np.ndarray, cov_x: np.ndarray,
                      setups: Sequence[int | None]) -> tuple[Placement, ...]:
    """The placements the fit ``x`` of ``problem`` carries, with their standard errors: the
    noise's share ``(D^T W^T W D)^-1`` and the arm's, ``G cov_x G^T`` with ``G`` d placement /
    d x (``cov_x`` the arm's covariance in x units)."""
    terms = problem.setups
    if terms is None:
        return ()
    plain = dataclasses.replace(problem, setups=None)
    values = terms.placement(plain.residuals_mm(x).reshape(-1, 3), problem.weights)
    q, r, keep = terms._basis(problem.weights)
    pinv = np.zeros((terms.n_terms, q.shape[0]))
    pinv[keep] = np.linalg.solve(r, q.T)
    k = len(x)
    jw = _whiten(problem.weights, plain.jacobian_mm(x).reshape(-1, 3, k)).reshape(-1, k)
    g = pinv @ jw
    cov = pinv @ pinv.T + g @ cov_x @ g.T
    return placements(terms, values, cov, setups)


def placed_targets_m(problem: FittedProblem, x: np.ndarray) -> np.ndarray:
    """(N, 3) m the holes where the fit's placements put them (the tags for a problem without)."""
    if problem.setups is None:
        return problem.targets_m
    plain = dataclasses.replace(problem, setups=None)
    values = problem.setups.placement(plain.residuals_mm(x).reshape(-1, 3), problem.weights)
    return problem.targets_m + problem.setups.displacement_mm(values) * 1e-3


def with_own_placements_m(residuals_m: np.ndarray, targets_m: np.ndarray, setups: Sequence[int | None],
                          carried: Sequence[int], centre_m: tuple[float, float]) -> np.ndarray:
    """Another arm's residuals (N, 3) m on the same poses against the holes where *its own* best
    placement of each ``carried`` setup puts them (unweighted least squares, setup by setup).

    A calibration in service is judged against a fit that carries placements on the same terms:
    each gets the plate where its own residuals put it (the one in service even fitted in sample,
    which favours it: never a promotion because the baseline was denied the re-clamp)."""
    r = np.asarray(residuals_m, float).reshape(-1, 3).copy()
    _, index = setup_index(setups)
    d = placement_columns_mm(np.asarray(targets_m, float) * 1e3, (centre_m[0] * 1e3, centre_m[1] * 1e3))
    for setup in carried:
        rows = index == setup
        if not rows.any():
            continue
        cols = d[rows].reshape(-1, 4)
        fitted = cols @ np.linalg.lstsq(cols, r[rows].reshape(-1) * 1e3, rcond=None)[0]
        r[rows] -= fitted.reshape(-1, 3) * 1e-3
    return r
