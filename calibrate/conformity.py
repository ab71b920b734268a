"""The ISO 14253-1 decision with three outcomes, and the uncertainty of each test value.

A test value (a length error ``|E|``, an articulation spread) is compared with
its MPE knowing its expanded uncertainty ``U`` (k = 2)::

    conforms           every value <= MPE - U           (proven within the specification)
    does_not_conform   some value  >  MPE + U           (proven beyond it)
    not_proven         otherwise                        (some value inside the uncertainty zone)

``U`` of a test value is the test's, not the arm's error: the artefact's
calibrated length (its certificate's U), the temperature (the artefact's
expansion, corrected to the temperature entered, and what that temperature is
not known to), and the arm's repeatability at that station (repeated seatings
of the tip at one location in one elbow).  The arm's own errors (its model,
its encoders' quantisation) are what the MPE limits, so they are not in ``U``.

Pure: no numpy beyond arithmetic on arrays, frozen dataclasses out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

COVERAGE_K = 2.0
#: values equal to a limit within this (mm) are at it, not over it (rounding of m -> mm)
EPS_MM = 1e-9
#: the reference temperature of a calibrated length (ISO 1)
REFERENCE_TEMPERATURE_C = 20.0
#: the standard uncertainty of a temperature entered for a session (K): a room thermometer read to 0.5 K
ENTERED_TEMPERATURE_U_K = 0.5


class Conformity(StrEnum):
    """The three outcomes of ISO 14253-1."""

    CONFORMS = "conforms"
    DOES_NOT_CONFORM = "does_not_conform"
    NOT_PROVEN = "not_proven"

    def words(self) -> str:
        return {Conformity.CONFORMS: "conforms (proven within MPE - U)",
                Conformity.DOES_NOT_CONFORM: "does not conform (proven beyond MPE + U)",
                Conformity.NOT_PROVEN: "not proven (inside the uncertainty zone)"}[self]


#: ``armcal verify``'s exit status of each outcome (docs/verification.md)
EXIT_CODES = {Conformity.CONFORMS: 0, Conformity.DOES_NOT_CONFORM: 1, Conformity.NOT_PROVEN: 8}


@dataclass(frozen=True)
class ValueGroup:
    """One kind of test value: ``value_mm`` (>= 0) against ``mpe_mm``, each with ``U_mm`` (k = 2)."""

    kind: str  # "plate length", "bar length", "articulation", ...
    value_mm: np.ndarray
    mpe_mm: np.ndarray
    U_mm: np.ndarray
    labels: tuple[str, ...] = ()  # what each value is, for the governing one's words
    #: a measured value beyond MPE + U proves non-conformance; a prediction (False) can only keep
    #: a result from ``conforms``: what is not measured proves nothing beyond the limit
    rejects: bool = True

    def __post_init__(self) -> None:
        n = np.asarray(self.value_mm).shape
        if np.asarray(self.mpe_mm).shape != n or np.asarray(self.U_mm).shape != n:
            raise ValueError("value_mm, mpe_mm and U_mm must have one shape")


@dataclass(frozen=True)
class ConformityDecision:
    """The outcome, and the test value that governs it (the one nearest to or farthest beyond its limit)."""

    outcome: Conformity
    kind: str | None  # the governing value's kind
    label: str | None
    value_mm: float | None
    mpe_mm: float | None
    U_mm: float | None  # the governing value's U (k = 2)
    U_max_mm: float  # the largest U of any measured test value
    reasons: tuple[str, ...] = ()  # what else decided
    U_by_kind: tuple[tuple[str, float], ...] = ()  # (kind, the largest U of its values), every kind decided on

    def to_dict(self) -> dict[str, object]:
        return {"decision": self.outcome.value, "U_mm": self.U_mm, "U_max_mm": self.U_max_mm, "k": COVERAGE_K,
                "U_by_kind_mm": dict(self.U_by_kind),
                "governing": None if self.kind is None else {
                    "kind": self.kind, "what": self.label, "value_mm": self.value_mm, "mpe_mm": self.mpe_mm,
                    "U_mm": self.U_mm},
                "reasons": list(self.reasons)}


def decide(groups: Sequence[ValueGroup], *, beyond: Sequence[str] = (), unproven: Sequence[str] = ()) -> ConformityDecision:
    """The ISO 14253-1 decision over every test value of ``groups``.

    ``beyond`` and ``unproven`` are findings outside the test values: any of
    ``beyond`` makes the outcome ``does_not_conform``; any of ``unproven``
    keeps it from ``conforms``.  A group that does not reject (a prediction)
    takes part in ``conforms`` only.  The governing value is the one with the
    largest ``value - (MPE + U)`` when the outcome is ``does_not_conform``,
    else the largest ``value - (MPE - U)``.
    """
    kinds, labels, v, m, u, rej = [], [], [], [], [], []
    for g in groups:
        n = int(np.asarray(g.value_mm).size)
        kinds += [g.kind] * n
        labels += list(g.labels) if len(g.labels) == n else [g.kind] * n
        v.append(np.abs(np.asarray(g.value_mm, float).reshape(-1)))
        m.append(np.asarray(g.mpe_mm, float).reshape(-1))
        u.append(np.asarray(g.U_mm, float).reshape(-1))
        rej.append(np.full(n, g.rejects))
    value, mpe, unc = (np.concatenate(x) if x else np.zeros(0) for x in (v, m, u))
    rejects = np.concatenate(rej) if rej else np.zeros(0, dtype=bool)
    if value.size == 0:
        return ConformityDecision(Conformity.NOT_PROVEN, None, None, None, None, None, 0.0,
                                  ("no test value",) + tuple(unproven) + tuple(beyond))
    over = np.where(rejects, value - (mpe + unc), -np.inf)
    if np.any(over > EPS_MM) or beyond:
        outcome = Conformity.DOES_NOT_CONFORM
        w = int(np.argmax(over))
    else:
        within = value - (mpe - unc)
        w = int(np.argmax(within))
        outcome = Conformity.CONFORMS if within[w] <= EPS_MM and not unproven else Conformity.NOT_PROVEN
    reasons = tuple(beyond) if outcome is Conformity.DOES_NOT_CONFORM else tuple(unproven)
    by_kind: dict[str, float] = {}
    for kind, x in zip(kinds, unc):
        by_kind[kind] = max(by_kind.get(kind, 0.0), float(x))
    measured = unc[rejects]
    return ConformityDecision(outcome, kinds[w], labels[w], float(value[w]), float(mpe[w]), float(unc[w]),
                              float(np.max(measured)) if measured.size else 0.0, reasons, tuple(by_kind.items()))


# ------------------------------------------------------------ the test value's U


@dataclass(frozen=True)
class Repeatability:
    """The arm's repeatability at the station: the standard uncertainty (k = 1, mm) of one probed
    point along one direction, from repeated seatings, and its degrees of freedom."""

    u_mm: float
    dof: int
    source: str  # "repeated seatings", or what stands in for them


def pooled_repeatability(groups: Sequence[np.ndarray], source: str = "repeated seatings") -> Repeatability | None:
    """Pooled from groups of measured positions (each ``(n, 3)`` mm, ``n >= 2``, one location in one
    elbow): ``u² = Σ |p − mean|² / (3 Σ (n − 1))``; None without a group of two."""
    ss, dof = 0.0, 0
    for g in groups:
        p = np.asarray(g, float).reshape(-1, 3)
        if len(p) < 2:
            continue
        ss += float(np.sum((p - p.mean(axis=0)) ** 2))
        dof += len(p) - 1
    return None if dof == 0 else Repeatability(math.sqrt(ss / (3.0 * dof)), dof, source)


@dataclass(frozen=True)
class Temperature:
    """The temperature of a test (°C) and its standard uncertainty (K): as entered, or, without
    an entry, anywhere in the station's allowed range (uniform: half-width / √3)."""

    t_c: float
    u_k: float
    entered: bool

    @staticmethod
    def of(entered_c: float | None, allowed_c: tuple[float, float], u_entered_k: float) -> Temperature:
        if entered_c is not None:
            return Temperature(float(entered_c), float(u_entered_k), True)
        lo, hi = allowed_c
        return Temperature(0.5 * (lo + hi), 0.5 * (hi - lo) / math.sqrt(3.0), False)


def bar_length_u_mm(length_mm: float, cert_U_mm: float, cte_per_k: float, cte_u_per_k: float,
                    temperature: Temperature, repeat: Repeatability | None) -> tuple[float, float, float, float]:
    """(U (k = 2), u_cal, u_thermal, u_repeat) in mm of the error of one measured bar length.

    ``u_cal = U_cert / 2``; the length is corrected to the temperature,
    ``L(T) = L20 (1 + α (T − 20))``, uncertain by ``L sqrt((α u_T)² + (u_α ΔT)²)``;
    each of the two ends is one seating: ``2 u_repeat²``.
    """
    u_cal = cert_U_mm / COVERAGE_K
    dt = temperature.t_c - REFERENCE_TEMPERATURE_C
    u_th = length_mm * math.hypot(cte_per_k * temperature.u_k, cte_u_per_k * dt)
    u_rep = 0.0 if repeat is None else repeat.u_mm
    return COVERAGE_K * math.sqrt(u_cal**2 + u_th**2 + 2.0 * u_rep**2), u_cal, u_th, u_rep


def corrected_length_mm(length_mm: float, cte_per_k: float, temperature_c: float) -> float:
    """The calibrated length (at 20 °C) at ``temperature_c``."""
    return length_mm * (1.0 + cte_per_k * (temperature_c - REFERENCE_TEMPERATURE_C))
