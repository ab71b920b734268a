"""The length error E from a calibrated bar measured in several positions (ISO 10360-12 style).

Each position's ends are probed (once or several times, each a seating of the
tip); the measured length is the distance between the means of the two ends'
seatings, and ``E = measured − L(T)``, ``L(T)`` the bar's calibrated length
corrected to the test's temperature.  Repeated seatings of one end in one
elbow give the arm's repeatability (:func:`calibrate.conformity.pooled_repeatability`).

Pure: numpy in, frozen dataclasses out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from calibrate.artefact import POSITION_NAMES, ArtefactConfig
from calibrate.conformity import (
    Repeatability,
    Temperature,
    ValueGroup,
    bar_length_u_mm,
    corrected_length_mm,
    pooled_repeatability,
)
from calibrate.errors import InputError
from calibrate.mpe import VerificationConfig


@dataclass(frozen=True)
class BarSeating:
    """One seating of the tip in one end of the bar: where the model measures it."""

    position: str
    end: str  # "A" or "B"
    elbow: str | None
    measured_m: tuple[float, float, float]
    pose_id: int | None = None
    counts: tuple[float, float, float] | None = None  # the seating's encoder counts, when known


@dataclass(frozen=True)
class BarLength:
    """One position's measured length and its error."""

    position: str
    n_a: int
    n_b: int
    measured_mm: float
    nominal_mm: float  # the calibrated length at the test's temperature
    e_mm: float
    mpe_mm: float
    U_mm: float  # k = 2


@dataclass(frozen=True)
class BarTest:
    """The bar's length test: every position with both ends probed."""

    artefact: ArtefactConfig
    temperature: Temperature
    lengths: tuple[BarLength, ...]
    incomplete: tuple[str, ...]  # positions with one end only
    u_cal_mm: float
    u_thermal_mm: float
    u_repeat_mm: float

    @property
    def e_max_mm(self) -> float | None:
        return max((abs(x.e_mm) for x in self.lengths), default=None)

    def test_values(self) -> ValueGroup:
        return ValueGroup("bar length", np.array([abs(x.e_mm) for x in self.lengths]),
                          np.array([x.mpe_mm for x in self.lengths]), np.array([x.U_mm for x in self.lengths]),
                          tuple(f"{self.artefact.name} in {x.position}" for x in self.lengths))

    def to_dict(self) -> dict[str, object]:
        return {"artefact": self.artefact.name, "kind": self.artefact.kind,
                "calibrated_length_mm": self.artefact.length_mm, "certificate": self.artefact.certificate,
                "temperature_c": self.temperature.t_c, "temperature_entered": self.temperature.entered,
                "u_cal_mm": self.u_cal_mm, "u_thermal_mm": self.u_thermal_mm, "u_repeat_mm": self.u_repeat_mm,
                "e_max_mm": self.e_max_mm, "incomplete": list(self.incomplete),
                "positions": [{"position": x.position, "n_a": x.n_a, "n_b": x.n_b, "measured_mm": x.measured_mm,
                               "nominal_mm": x.nominal_mm, "e_mm": x.e_mm, "mpe_mm": x.mpe_mm, "U_mm": x.U_mm}
                              for x in self.lengths]}


def bar_repeatability(seatings: Sequence[BarSeating]) -> Repeatability | None:
    """The repeatability of the seatings of one end in one elbow, repeated (None: no repeat)."""
    groups: dict[tuple[str, str, str | None], list[tuple[float, float, float]]] = {}
    for s in seatings:
        groups.setdefault((s.position, s.end, s.elbow), []).append(s.measured_m)
    return pooled_repeatability([np.array(g) * 1e3 for g in groups.values()], "repeated seatings of the bar's ends")


def bar_test(artefact: ArtefactConfig, seatings: Sequence[BarSeating], mpe: VerificationConfig,
             temperature: Temperature, repeat: Repeatability | None) -> BarTest:
    """E of every position whose two ends were probed.

    Raises
    ------
    InputError
        No position has both ends probed.
    """
    ends: dict[str, dict[str, list[tuple[float, float, float]]]] = {}
    for s in seatings:
        ends.setdefault(s.position, {"A": [], "B": []})[s.end].append(s.measured_m)
    nominal = corrected_length_mm(artefact.length_mm, artefact.cte_per_k, temperature.t_c)
    U, u_cal, u_th, u_rep = bar_length_u_mm(nominal, artefact.U_mm, artefact.cte_per_k, artefact.cte_u_per_k,
                                            temperature, repeat)
    lengths, incomplete = [], []
    for name in sorted(ends, key=lambda n: (POSITION_NAMES.index(n) if n in POSITION_NAMES else 99, n)):
        a, b = ends[name]["A"], ends[name]["B"]
        if not a or not b:
            incomplete.append(name)
            continue
        measured = float(np.linalg.norm(np.mean(a, axis=0) - np.mean(b, axis=0))) * 1e3
        lengths.append(BarLength(name, len(a), len(b), measured, nominal, measured - nominal,
                                 float(mpe.mpe_e_mm(nominal)), U))
    if not lengths:
        raise InputError(f"artefact {artefact.name}: no position has both ends probed (probe end A and end B)")
    return BarTest(artefact, temperature, tuple(lengths), tuple(incomplete), u_cal, u_th, u_rep)

