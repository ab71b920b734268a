"""Which parameters the data can determine, and what the fitted ones mean.

With position-only data some parameter directions leave the tip where it
is: at the nominal arm alpha3 does nothing (de = 0), and d2, d3 and de all
slide the tip along the same axis while alpha2 = alpha3 = 0, so only their
sum is seen.  :func:`analyse` finds such directions itself from the
column-scaled Jacobian, keeps a maximal well-conditioned subset of the free
parameters (in a fixed order of preference; then, while the kept columns'
smallest singular value is below :data:`DEPENDENCE_TOL`, drops the parameter
dominating that direction), and describes what each kept parameter then
stands for ("d2 + d3 + de").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrate.params import INDEX, PARAM_NAMES, PARAM_UNITS

#: order in which equivalent parameters are kept: encoder zeros, then the
#: lengths, then the twists (the twist of a zero-length offset last)
PREFERENCE = (
    "zero1", "zero2", "zero3",
    "a0", "a2", "a3", "d1", "a1", "d2", "d3", "de",
    "alpha0", "alpha1", "alpha2", "alpha3",
)
#: a column whose component outside the kept columns' span is below this
#: fraction of its length adds nothing the data can tell apart (its standard
#: error would be 1000x that of a cleanly separated parameter or worse); on
#: a well-spread plate session the smallest genuine fraction is about 0.1,
#: on a single plate height alpha1's is about 0.004 (kept, and flagged by
#: the condition number)
DEPENDENCE_TOL = 1e-3
#: above this condition number of the scaled Jacobian the report warns
POOR_CONDITION = 1e3


@dataclass(frozen=True)
class Identifiability:
    """Outcome of :func:`analyse` for one data set and parameter set."""

    identified: np.ndarray  # bool (15,)
    combinations: tuple[str, ...]
    notes: tuple[str, ...]
    condition_number: float
    singular_values: np.ndarray


def _format_term(name: str, coef: float, kept_unit: str) -> str:
    unit = PARAM_UNITS[INDEX[name]]
    mag = abs(coef)
    if unit == kept_unit and abs(mag - 1.0) < 1e-3:
        body = name
    elif unit == kept_unit:
        body = f"{mag:.3g}*{name}"
    else:
        to = "mm" if kept_unit == "m" else "deg"
        frm = "mm" if unit == "m" else "deg"
        body = f"{mag:.3g} {to}/{frm}*{name}"
    return ("- " if coef < 0 else "+ ") + body


def analyse(jac_scaled: np.ndarray, free: np.ndarray, n_poses: int) -> Identifiability:
    """Identifiable subset of the free parameters from a scaled Jacobian.

    Parameters
    ----------
    jac_scaled : ndarray, shape (3N, 15)
        Jacobian of the residuals (mm) w.r.t. all 15 parameters in deg and mm.
    free : ndarray of bool, shape (15,)
        The parameter set's free parameters.
    n_poses : int
        Number of poses N; at most ``3N - 1`` parameters are kept so that a
        residual variance (and standard errors) can be estimated.

    Returns
    -------
    Identifiability
    """
    norms = np.linalg.norm(jac_scaled, axis=0)
    unit_cols = jac_scaled / np.where(norms > 0, norms, 1.0)
    kept, no_effect, dependent, no_room = _greedy_columns(unit_cols, norms, free, max(0, 3 * n_poses - 1))
    _drop_near_dependences(unit_cols, kept, dependent)
    identified = np.zeros(len(PARAM_NAMES), dtype=bool)
    identified[kept] = True
    combinations = _combinations(jac_scaled, kept, dependent)
    notes = _notes(no_effect, dependent, no_room, combinations, n_poses, len(kept), int(free.sum()))
    if kept:
        sv = np.linalg.svd(unit_cols[:, kept], compute_uv=False)
        cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    else:
        sv, cond = np.zeros(0), float("nan")
    return Identifiability(identified, combinations, tuple(notes), cond, sv)


def _greedy_columns(unit_cols: np.ndarray, norms: np.ndarray, free: np.ndarray,
                    max_rank: int) -> tuple[list[int], list[str], list[str], list[str]]:
    """The free parameters kept in :data:`PREFERENCE` order, each if its column has an effect,
    is not nearly dependent on those kept before it and leaves room for a residual variance;
    with the names set aside for each of those reasons."""
    biggest = norms[free].max() if free.any() else 1.0
    kept: list[int] = []
    basis = np.zeros((unit_cols.shape[0], 0))
    no_effect: list[str] = []
    dependent: list[str] = []
    no_room: list[str] = []
    for name in PREFERENCE:
        j = INDEX[name]
        if not free[j]:
            continue
        if norms[j] <= 1e-9 * biggest:
            no_effect.append(name)
            continue
        col = unit_cols[:, j]
        resid = col - basis @ (basis.T @ col)
        if np.linalg.norm(resid) < DEPENDENCE_TOL:
            dependent.append(name)
            continue
        if len(kept) >= max_rank:
            no_room.append(name)
            continue
        kept.append(j)
        basis = np.linalg.qr(unit_cols[:, kept])[0]
    return kept, no_effect, dependent, no_room


def _drop_near_dependences(unit_cols: np.ndarray, kept: list[int], dependent: list[str]) -> None:
    """A near-dependence among several kept columns (none nearly dependent on the ones before
    it) shows as a small singular value: drop the parameter that dominates its direction,
    latest in preference first on ties (``kept`` and ``dependent`` are updated in place)."""
    while len(kept) > 1:
        _, sv, vt = np.linalg.svd(unit_cols[:, kept], full_matrices=False)
        if sv[-1] >= DEPENDENCE_TOL:
            break
        weight = np.abs(vt[-1])
        drop = max(range(len(kept)), key=lambda i: (round(float(weight[i]), 6), i))
        dependent.append(PARAM_NAMES[kept.pop(drop)])


def _combinations(jac_scaled: np.ndarray, kept: list[int], dependent: list[str]) -> tuple[str, ...]:
    """What each kept parameter stands for: a held column expressed in the kept ones."""
    combos: dict[int, list[str]] = {j: [] for j in kept}
    if kept and dependent:
        sub = jac_scaled[:, kept]
        for name in dependent:
            coef, *_ = np.linalg.lstsq(sub, jac_scaled[:, INDEX[name]], rcond=None)
            for c, j in zip(coef, kept):
                if abs(c) > 1e-3:
                    combos[j].append(_format_term(name, float(c), PARAM_UNITS[j]))
    return tuple(" ".join([PARAM_NAMES[j]] + combos[j]) for j in sorted(kept) if combos[j])


def _notes(no_effect: list[str], dependent: list[str], no_room: list[str], combinations: tuple[str, ...],
           n_poses: int, n_kept: int, n_free: int) -> list[str]:
    """The analysis in words: what was held at nominal, and why."""
    notes: list[str] = []
    if no_effect:
        notes.append(
            f"{', '.join(no_effect)}: no effect on the tip position with these data; held at nominal"
        )
    if dependent:
        notes.append(
            f"{', '.join(dependent)}: not separable from the identified parameters; held at nominal"
            + (f" (identified combinations: {'; '.join(combinations)})" if combinations else "")
        )
    if no_room:
        notes.append(
            f"only {n_poses} poses ({3 * n_poses} coordinates): {n_kept} of "
            f"{n_free} free parameters fitted; {', '.join(no_room)} held at nominal "
            "(capture more poses to fit them)"
        )
    return notes
