"""Which encoder terms a fit carries: forward selection by a penalised χ², where the poses hold them.

A term (one joint's first or second harmonic, :mod:`calibrate.encoder_model`)
adds two coefficients.  The rule (docs/calibration.md, "Encoder harmonics in
the model", has the figures that chose it):

1. no term below :data:`MIN_LOCATIONS` distinct locations (never at the 12
   poses of a quick calibration), and only in ``lm`` fits with the noise
   model, the encoder zeros free and the option on (:func:`skip_reason`);
2. a term is a candidate only where the poses hold it: its coefficients'
   data fraction (``1 - posterior / prior variance``) at least
   :data:`MIN_DATA_FRACTION`;
3. from the fit of the 15 parameters every candidate is scored by the χ²
   drop a Gauss-Newton step with it would bring, divided by the larger
   model's χ² per degree of freedom when that is above 1 (noise the model
   does not have must not pass for a harmonic); the best enters, refitted,
   when its drop exceeds :func:`term_price` (17.4: the drop a term the arm
   does not have reaches with probability 0.001 over the six tried), and
   the step repeats until none passes;
4. no term where the fit without terms fails with a cause other than noise
   or an encoder harmonic (:data:`TERM_CAUSES`): a probe change, a moved
   plate or a session's height is that cause.

Only ``lm`` fits carry terms: the swarms search the 15 parameters' box, and
their cost's Gram form (:mod:`calibrate.problem`) assumes the pose basis does
not move with the parameters.  The terms the poses cannot hold are allowed
for in the k = 2 bound (:func:`bound_model`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from calibrate.encoder_model import (
    CANDIDATES,
    PRIOR_SIGMA_DEG,
    EncoderProblem,
    EncoderTerms,
    Term,
    term_name,
)
from calibrate.errors import InputError
from calibrate.params import N_PARAMS, ZERO
from calibrate.problem import SCALE, Problem
from calibrate.solver_base import SEARCH_SIGMAS, SolverResult
from calibrate.systematic import P_FINDING

#: fewest distinct locations at which a fit may carry encoder terms
MIN_LOCATIONS = 36
#: a term is a candidate only where the poses hold it: the data shrink each of its coefficients'
#: prior variance by at least this fraction
MIN_DATA_FRACTION = 0.9

Refit = Callable[[EncoderProblem, np.ndarray], SolverResult]


def term_price(n_candidates: int = len(CANDIDATES), p_limit: float = P_FINDING) -> float:
    """The χ² drop a term (two coefficients) must buy: ``2 ln(n / p)``, the drop a term the poses do
    not carry reaches with probability ``p`` over the ``n`` terms tried (its drop is χ² with two
    degrees of freedom, ``P(drop > c) = exp(-c / 2)``): 17.4 for the six terms at the targeted
    tests' alarm level :data:`calibrate.systematic.P_FINDING`."""
    return 2.0 * float(np.log(n_candidates / p_limit))


@dataclass(frozen=True)
class TermTrial:
    """One term tried at one step: the χ² drop it bought (scaled as the rule says)."""

    term: Term
    drop: float
    entered: bool
    data_fraction: float = 0.0  # the smaller of its two coefficients' 1 - posterior / prior variance


@dataclass(frozen=True)
class Selection:
    """What the rule chose and why: the terms carried, every trial, the price, or why none was tried."""

    terms: tuple[Term, ...]
    trials: tuple[TermTrial, ...]
    price: float
    skipped: str = ""

    def describe(self) -> str:
        if self.skipped:
            return f"encoder terms not tried: {self.skipped}"
        if not self.terms:
            best = max((t.drop for t in self.trials), default=0.0)
            return (f"no encoder term carried: none lowered χ² by more than {self.price:.1f} "
                    f"(the largest drop {best:.1f})")
        return ("encoder terms carried: " + ", ".join(term_name(t) for t in self.terms)
                + f" (each lowered χ² by more than {self.price:.1f})")

    def to_dict(self) -> dict:
        return {"terms": [list(t) for t in self.terms], "price": self.price, "skipped": self.skipped,
                "trials": [{"term": list(t.term), "drop": t.drop, "entered": t.entered,
                            "data_fraction": t.data_fraction} for t in self.trials]}


#: what a fit without terms may be called and still be given them: a cause the targeted tests
#: name otherwise (a probe change, a moved plate, a session's height) is that cause, not a harmonic
TERM_CAUSES = ("", "noise", "encoder_error")


@dataclass(frozen=True)
class Gate:
    """What decides whether the rule applies at all: the locations, the fit's method and noise
    model, its options, and the cause the goodness of fit names without terms."""

    n_locations: int
    method: str = "lm"
    weighting: str = "joint"
    enabled: bool = True
    named: str = ""


def skip_reason(problem: Problem, gate: Gate) -> str:
    """Why a fit carries no term whatever its residuals ("" when the rule applies)."""
    if not gate.enabled:
        return "turned off in the fit's options"
    if gate.weighting != "joint":
        return "the unweighted fit has no χ² to judge them by"
    if gate.method != "lm":
        return f"method {gate.method} fits the 15 parameters only"
    if not np.all(np.isin(np.arange(N_PARAMS)[ZERO], problem.free_idx)):
        return "the encoder zeros are not fitted"
    if gate.n_locations < MIN_LOCATIONS:
        return f"{gate.n_locations} locations (at least {MIN_LOCATIONS} needed)"
    if gate.named not in TERM_CAUSES:
        return f"the fit without them is {gate.named}"
    return ""


def _dof(n_locations: int, n_x: int) -> float:
    return max(3.0 * n_locations - n_x, 1.0)


def _screen(current: EncoderProblem, x: np.ndarray, cost: float, n_locations: int) -> list[TermTrial]:
    """Every term not carried yet, scored from the fit where it stands: the χ² drop a Gauss-Newton
    step with the term would bring (one Jacobian for all of them; the problem is nearly linear
    there, so it is the refit's drop), scaled as the rule says, and how well the poses hold it."""
    todo = [t for t in CANDIDATES if t not in current.terms]
    if not todo:
        return []
    n_x = len(x)
    big = current.with_terms((*current.terms, *todo))
    xb = np.concatenate([x, np.zeros(2 * len(todo))])
    jac, r = big.jacobian(xb), big.residuals(xb)
    jtj, g = jac.T @ jac, jac.T @ r
    out = []
    for i, term in enumerate(todo):
        cols = np.r_[np.arange(n_x), n_x + 2 * i, n_x + 2 * i + 1]
        h, gi = jtj[np.ix_(cols, cols)], g[cols]
        n = np.sqrt(np.maximum(np.diag(h), 1e-300))
        step = np.linalg.lstsq(h / np.outer(n, n), gi / n, rcond=None)[0]
        drop = max(float((gi / n) @ step), 0.0)
        post = np.diag(np.linalg.pinv(h))[-2:]
        scale = max(1.0, (cost - drop) / _dof(n_locations, n_x + 2))
        out.append(TermTrial(term, drop / scale, False, float(np.min(1.0 - post / PRIOR_SIGMA_DEG**2))))
    return out


def _step(current: EncoderProblem, result: SolverResult, n_locations: int, price: float,
          refit: Refit) -> tuple[list[TermTrial], tuple[EncoderProblem, SolverResult] | None]:
    """The terms screened; the best one the poses hold refitted, and taken if it pays its price."""
    trials = _screen(current, result.x, result.cost, n_locations)
    held = [t for t in trials if t.data_fraction >= MIN_DATA_FRACTION]
    best = max(held, key=lambda t: t.drop) if held else None
    if best is None or best.drop <= price:
        return trials, None
    bigger = current.with_terms((*current.terms, best.term))
    res = refit(bigger, np.concatenate([result.x, np.zeros(2)]))
    drop = (result.cost - res.cost) / max(1.0, res.cost / _dof(n_locations, len(res.x)))
    entered = TermTrial(best.term, float(drop), drop > price, best.data_fraction)
    trials = [entered if t is best else t for t in trials]
    return trials, ((bigger, res) if entered.entered else None)


def select_terms(problem: Problem, result: SolverResult, gate: Gate,
                 refit: Refit) -> tuple[EncoderProblem, SolverResult, Selection]:
    """The problem with the terms the rule chooses, its fit, and the selection in words.

    ``result`` is the fit of ``problem`` (the 15 parameters); ``refit(problem, x0)`` fits a
    problem from ``x0`` (the fit's own method and loss)."""
    current = EncoderProblem.of(problem)
    price = term_price()
    skipped = skip_reason(problem, gate)
    n_locations = gate.n_locations
    if skipped:
        return current, result, Selection((), (), price, skipped)
    trials: list[TermTrial] = []
    while True:
        tried, chosen = _step(current, result, n_locations, price, refit)
        trials += tried
        if chosen is None:
            break
        current, result = chosen
    return current, result, Selection(current.terms, tuple(trials), price)


def extended_bounds(bounds: tuple[np.ndarray, np.ndarray], n_coefficients: int) -> tuple[np.ndarray, np.ndarray]:
    """The search box with the terms' coefficients: :data:`SEARCH_SIGMAS` prior sigmas about 0."""
    half = np.full(n_coefficients, SEARCH_SIGMAS * PRIOR_SIGMA_DEG)
    return np.concatenate([bounds[0], -half]), np.concatenate([bounds[1], half])


def unheld_terms(selection: Selection) -> tuple[Term, ...]:
    """The terms the poses cannot hold (data fraction below :data:`MIN_DATA_FRACTION` when last
    tried): never fitted, but a harmonic of the datasheet's size there is allowed for in the bound."""
    last: dict[Term, TermTrial] = {t.term: t for t in selection.trials}
    return tuple(t for t, trial in last.items() if t not in selection.terms and trial.data_fraction < MIN_DATA_FRACTION)


def describe_unheld(selection: Selection) -> str:
    """The terms the poses cannot hold, in words ("" when there are none)."""
    last: dict[Term, TermTrial] = {t.term: t for t in selection.trials}
    unheld = unheld_terms(selection)
    if not unheld:
        return ""
    parts = ", ".join(f"{term_name(t)} (data fraction {last[t].data_fraction:.2f})" for t in unheld)
    return (f"encoder terms the poses cannot separate from the zeros and lengths: {parts}; not fitted, "
            f"the k = 2 bound allows for a harmonic of {PRIOR_SIGMA_DEG:g}° a coefficient on each")


@dataclass(frozen=True)
class BoundModel:
    """What the k = 2 bound samples: the 15 parameters' covariance and the encoder terms' (carried
    ones with their fitted coefficients, unheld ones at 0 with the datasheet's prior), each widened
    by what an unheld harmonic would move the fit."""

    covariance15: np.ndarray
    encoder: EncoderTerms

    def to_dict(self) -> dict:
        """As the calibration stores it (``covariance`` 15x15 in deg and m, ``encoder_terms``)."""
        return {"covariance": [[float(v) for v in row] for row in self.covariance15],
                "encoder_terms": self.encoder.to_dict()}

    @classmethod
    def from_dict(cls, d: Mapping) -> BoundModel:
        """The model from :meth:`to_dict` (a stored calibration's record); an InputError names what
        does not fit."""
        try:
            cov = np.asarray(d["covariance"], float).reshape(N_PARAMS, N_PARAMS)
            terms = d["encoder_terms"]
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"the calibration's bound model cannot be read: {err}") from err
        return cls(cov, EncoderTerms.from_dict(terms))


def bound_model(problem: EncoderProblem, x: np.ndarray, cov_x: np.ndarray, unheld: tuple[Term, ...]) -> BoundModel | None:
    """The fit's error with the unheld terms' harmonics allowed for (None when there are none).

    A harmonic ``b ~ N(0, PRIOR_SIGMA_DEG^2 I)`` the fit does not carry moves its estimate by
    ``M b``, ``M = -H^-1 J_x^T J_b`` (``H`` the fit's normal matrix with the prior rows, ``J`` the
    whitened residuals' Jacobian at the poses), and the model's error is then ``(M b, -b)``: the
    joint covariance ``[[C + M S M^T, M S], [S M^T, S]]`` with ``S`` the prior's.
    """
    if not unheld:
        return None
    big = problem.with_terms((*problem.terms, *unheld))
    n_x, n_b, n3 = len(x), 2 * len(unheld), 3 * problem.n_poses
    jac = big.jacobian(np.concatenate([x, np.zeros(n_b)]))[:n3]
    jtj, _, _ = problem.normal_equations(x)
    alias = -np.linalg.lstsq(jtj, jac[:, :n_x].T @ jac[:, n_x:], rcond=None)[0]  # (n_x, n_b)
    prior = PRIOR_SIGMA_DEG**2 * np.eye(n_b)
    cov = np.block([[cov_x + alias @ prior @ alias.T, alias @ prior], [prior @ alias.T, prior]])
    k, idx = problem.n_kinematic, problem.free_idx
    cov15 = np.zeros((N_PARAMS, N_PARAMS))
    cov15[np.ix_(idx, idx)] = cov[:k, :k] / np.outer(SCALE[idx], SCALE[idx])
    return BoundModel(cov15, big.encoder_terms(np.concatenate([x, np.zeros(n_b)]), cov))
