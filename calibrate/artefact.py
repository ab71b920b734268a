"""An independent length artefact (a ball bar or a length bar) and its positions in the volume.

The plate calibrates the arm; a calibrated bar, which no fit has seen,
verifies it the way ISO 10360-12 does: its two ends (conical seats or balls)
are probed in several positions and orientations through the volume, and
each position's length error ``E = measured length − calibrated length at the
temperature`` is judged against ``MPE_E``.

Configuration, one table per artefact (``[[artefacts]]``)::

    [[artefacts]]
    name = "bar-200"
    kind = "length_bar"            # or "ball_bar"
    length_mm = 200.0012           # calibrated, at 20 °C
    U_mm = 0.002                   # its certificate's expanded uncertainty (k = 2)
    cte_per_k = 11.5e-6            # expansion coefficient (steel), and its standard uncertainty
    cte_u_per_k = 1.0e-6
    certificate = "DKD-K-12345 2026-0412"
    calibrated_on = 2026-04-12

The positions (:data:`POSITIONS`) are ISO 10360-2/-12-style: the bar through
the volume's centre along x, along y, rising in x-z, and along the four space
diagonals.  The configuration model imports no numpy (the settings load it).
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from calibrate.station import Finite, Text

if TYPE_CHECKING:
    from calibrate.station import StationConfig

Name = Annotated[str, Field(strict=True, min_length=1, max_length=40, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")]


class ArtefactConfig(BaseModel):
    """One calibrated length artefact (a ``[[artefacts]]`` table)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: Name
    kind: Literal["ball_bar", "length_bar"] = "length_bar"
    length_mm: Finite = Field(gt=0, le=2000)
    U_mm: Finite = Field(ge=0, le=1.0)  # the certificate's expanded uncertainty, k = 2
    cte_per_k: Finite = Field(11.5e-6, ge=0, le=1e-4)
    cte_u_per_k: Finite = Field(1.0e-6, ge=0, le=1e-4)
    certificate: Text | None = None
    calibrated_on: dt.date | None = None

    def describe(self) -> str:
        cert = f", certificate {self.certificate}" if self.certificate else ", no certificate named"
        when = f" of {self.calibrated_on.isoformat()}" if self.calibrated_on else ""
        return (f"{self.kind.replace('_', ' ')} {self.name}: {self.length_mm:.4f} mm at 20 °C, "
                f"U = {self.U_mm:.4f} mm (k = 2), α = {self.cte_per_k * 1e6:g} µm/(m·K){cert}{when}")


ENDS = ("A", "B")


@dataclass(frozen=True)
class Position:
    """A bar position: a direction through the volume's centre, given by two corners of the volume
    box as fractions (0 = low, 1 = high) of x, y and z; end A is towards ``start``."""

    name: str
    words: str
    start: tuple[float, float, float]
    end: tuple[float, float, float]


POSITIONS: tuple[Position, ...] = (
    Position("P1", "along x, mid-height", (0.0, 0.5, 0.5), (1.0, 0.5, 0.5)),
    Position("P2", "along y, mid-height", (0.5, 0.0, 0.5), (0.5, 1.0, 0.5)),
    Position("P3", "rising in x-z (the steepest the volume holds)", (0.0, 0.5, 0.0), (1.0, 0.5, 1.0)),
    Position("P4", "space diagonal, low x-y corner rising", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
    Position("P5", "space diagonal, high x low y rising", (1.0, 0.0, 0.0), (0.0, 1.0, 1.0)),
    Position("P6", "space diagonal, low x high y rising", (0.0, 1.0, 0.0), (1.0, 0.0, 1.0)),
    Position("P7", "space diagonal, high x-y corner rising", (1.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
)
POSITION_NAMES = tuple(p.name for p in POSITIONS)
#: the interim check's three positions (``armcal check``): a horizontal, a rising and a diagonal one
CHECK_POSITIONS = ("P2", "P3", "P4")


def position(name: str) -> Position:
    """The position called ``name`` (``P1`` .. ``P7``); ValueError naming the choices."""
    for p in POSITIONS:
        if p.name == name.strip().upper():
            return p
    raise ValueError(f"no bar position {name!r}: one of {', '.join(POSITION_NAMES)}")


def end_points_m(station: StationConfig, pos: Position, length_mm: float
                 ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Where ends A and B of a bar of ``length_mm`` lie in position ``pos`` (frame 0, m): centred in the
    plate's volume box along the position's direction.

    Raises
    ------
    ValueError
        The bar does not fit inside the volume in that position.
    """
    box = station.plate.volume_m()
    lo = [b[0] for b in box]
    size = [b[1] - b[0] for b in box]
    a = [lo[k] + pos.start[k] * size[k] for k in range(3)]
    b = [lo[k] + pos.end[k] * size[k] for k in range(3)]
    span = math.dist(a, b)
    half = length_mm / 2000.0
    if 2 * half > span + 1e-12:
        raise ValueError(f"a {length_mm:g} mm bar does not fit position {pos.name} ({pos.words}): the volume "
                         f"holds {span * 1e3:.0f} mm in that direction")
    c = [(a[k] + b[k]) / 2.0 for k in range(3)]
    u = [(b[k] - a[k]) / span for k in range(3)]
    end_a = (c[0] - half * u[0], c[1] - half * u[1], c[2] - half * u[2])
    end_b = (c[0] + half * u[0], c[1] + half * u[1], c[2] + half * u[2])
    return end_a, end_b


def fitting_positions(station: StationConfig, length_mm: float) -> list[Position]:
    """The positions a bar of ``length_mm`` fits in."""
    out = []
    for p in POSITIONS:
        try:
            end_points_m(station, p, length_mm)
        except ValueError:
            continue
        out.append(p)
    return out
