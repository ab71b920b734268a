"""The AS5040's own imperfections, per simulated encoder (pure computation).

A perfect encoder reads ``floor(position)``, where ``position`` is the
shaft's angle in counts from the chip's zero (0 <= position < 1024).  A real
AS5040 adds, per chip (see ``docs/simulator.md``, "Encoder imperfections"):

- **integral non-linearity**, a fixed error of the angle it reads, modelled as
  its first and second harmonics of the chip's angle ``psi_deg``
  (``360 * position / 1024``)::

      error_deg(psi) = sum over harmonics of amplitude_deg * sin(order * psi + phase_deg)

  (the datasheet bounds the INL of a centred magnet by +-0.5 deg);
- **magnet eccentricity**: a magnet off the rotation axis by
  ``eccentricity_mm`` adds a first harmonic of
  :data:`ECCENTRICITY_DEG_PER_MM` deg a millimetre at ``eccentricity_phase_deg``,
  and beyond :data:`LIN_ECCENTRICITY_MM` the chip raises LIN;
- **flicker**: at rest, a fraction ``flicker_fraction`` of the samples read
  the neighbouring count on the side the shaft is nearer to;
- **field out of range**: ``field`` ``weak`` (MagDEC: the magnet too far
  from the chip), ``strong`` (MagINC: too close) or ``out_of_range`` (both:
  the position is invalid), and CORDIC overflow (COF) or the linearity alarm
  (LIN) on a fraction of the samples.

The static errors (harmonics, eccentricity) are a function of the angle and
belong to the pose (:class:`firmware_sim.arm.SimulatedArm`); the per-sample
ones (flicker, COF, LIN fractions) are drawn by the board's engine from
uniform numbers it passes in, so this module reads no clock and draws
nothing itself.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from enum import StrEnum
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from armcal.errors import InputError
from calibrate.station import Finite, validation_message

COUNTS_PER_TURN = 1024
ECCENTRICITY_DEG_PER_MM = 3.6
"""Error amplitude of an off-centre magnet: 0.25 mm (the datasheet's displacement
tolerance) adds 0.9 deg to the +-0.5 deg of a centred one, the +-1.4 deg INL the
datasheet gives over that tolerance."""
LIN_ECCENTRICITY_MM = 0.5
"""An eccentricity beyond this (twice the datasheet's displacement tolerance) raises LIN."""
MAX_HARMONIC_DEG = 5.0
"""Largest harmonic amplitude accepted: ten times the datasheet's INL bound."""
N_DRAWS = 3
"""Uniform numbers an encoder takes per sample: flicker, COF, LIN."""

Fraction = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0.0, le=1.0)]


class MagnetField(StrEnum):
    """What the chip says of the magnet's field (the MagINC and MagDEC bits)."""

    OK = "ok"
    STRONG = "strong"              # MagINC: the magnet too close to the chip
    WEAK = "weak"                  # MagDEC: the magnet too far from the chip
    OUT_OF_RANGE = "out_of_range"  # both: no magnet, or far out of range; the position is invalid


class Harmonic(BaseModel):
    """One harmonic of the integral non-linearity: ``amplitude_deg * sin(order * psi + phase_deg)``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    order: Literal[1, 2]
    amplitude_deg: Finite = Field(ge=-MAX_HARMONIC_DEG, le=MAX_HARMONIC_DEG)
    phase_deg: Finite = Field(0.0, ge=-360.0, le=360.0)


class EncoderImperfections(BaseModel):
    """One simulated AS5040's imperfections (all off by default: a perfect encoder)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    harmonics: tuple[Harmonic, ...] = ()
    eccentricity_mm: Finite = Field(0.0, ge=0.0, le=2.0)
    eccentricity_phase_deg: Finite = Field(0.0, ge=-360.0, le=360.0)
    flicker_fraction: Fraction = 0.0
    field: MagnetField = MagnetField.OK
    cof_fraction: Fraction = 0.0
    lin_fraction: Fraction = 0.0

    @property
    def has_static_error(self) -> bool:
        """Whether the count read differs from a perfect encoder's at some angle."""
        return bool(self.harmonics) or self.eccentricity_mm > 0

    @property
    def draws_per_sample(self) -> bool:
        """Whether a sample needs uniform numbers (flicker, COF or LIN fractions)."""
        return self.flicker_fraction > 0 or self.cof_fraction > 0 or self.lin_fraction > 0

    def error_deg(self, chip_angle_deg: float) -> float:
        """The angle error (deg) the chip adds at its own angle ``chip_angle_deg``."""
        err = 0.0
        for h in self.harmonics:
            err += h.amplitude_deg * math.sin(math.radians(h.order * chip_angle_deg + h.phase_deg))
        if self.eccentricity_mm > 0:
            amplitude = ECCENTRICITY_DEG_PER_MM * self.eccentricity_mm
            err += amplitude * math.sin(math.radians(chip_angle_deg + self.eccentricity_phase_deg))
        return err

    def position_read(self, position_counts: float) -> float:
        """The position (counts, 0..1024) the chip reads when the shaft is at ``position_counts``."""
        psi_deg = 360.0 * position_counts / COUNTS_PER_TURN
        read = position_counts + self.error_deg(psi_deg) * COUNTS_PER_TURN / 360.0
        return read % COUNTS_PER_TURN

    def sample(self, count: int, position_counts: float | None, draws: Sequence[float]) -> tuple[int, frozenset[str]]:
        """One sample's count and status faults (names of ``firmware_sim.faults.ENCODER_FLAGS``).

        Parameters
        ----------
        count : int
            The count the chip reads at rest (its static errors included).
        position_counts : float or None
            The position that count truncates (None: not known, no flicker).
        draws : sequence of float
            :data:`N_DRAWS` uniform numbers in [0, 1): flicker, COF, LIN.
        """
        flags: set[str] = set()
        if position_counts is not None and draws[0] < self.flicker_fraction:
            nearer_up = position_counts - math.floor(position_counts) >= 0.5
            count = (count + (1 if nearer_up else -1)) % COUNTS_PER_TURN
        if draws[1] < self.cof_fraction:
            flags.add("cof")
        if self.eccentricity_mm > LIN_ECCENTRICITY_MM or draws[2] < self.lin_fraction:
            flags.add("lin")
        if self.field in (MagnetField.STRONG, MagnetField.OUT_OF_RANGE):
            flags.add("mag_inc")
        if self.field in (MagnetField.WEAK, MagnetField.OUT_OF_RANGE):
            flags.add("mag_dec")
        return count, frozenset(flags)


def read_encoders(
    encoders: Sequence[EncoderImperfections],
    counts: Sequence[int],
    positions_counts: Sequence[float | None] | None,
    draws: Sequence[Sequence[float]] | None,
) -> tuple[list[int], list[set[str]]]:
    """One sample of the three encoders: each count and its status faults (``ENCODER_FLAGS`` names).

    Parameters
    ----------
    encoders : three EncoderImperfections
    counts, positions_counts : the pose's (``ArmPose.counts``, ``ArmPose.positions_counts``)
    draws : (3, N_DRAWS) uniform numbers in [0, 1), or None when no encoder draws per sample
    """
    out_counts = list(counts)
    flags: list[set[str]] = [set(), set(), set()]
    positions = positions_counts or (None, None, None)
    for j, enc in enumerate(encoders):
        out_counts[j], own = enc.sample(out_counts[j], positions[j], draws[j] if draws is not None else _NO_DRAWS)
        flags[j] |= own
    return out_counts, flags


_NO_DRAWS = (1.0,) * N_DRAWS  # never below a fraction: nothing drawn happens

PERFECT = EncoderImperfections()
PERFECT_ENCODERS: tuple[EncoderImperfections, EncoderImperfections, EncoderImperfections] = (PERFECT,) * 3

def checked_encoder(fields: Mapping[str, object], where: str) -> EncoderImperfections:
    """``fields`` as one encoder's imperfections, or one :class:`InputError` naming ``where`` and the field."""
    try:
        return EncoderImperfections.model_validate(dict(fields))
    except ValidationError as err:
        loc, msg = validation_message(err, EncoderImperfections)
        raise InputError(f"{where}: {loc}: {msg}") from err


def encoders_from_config(table: object, source: str) -> dict[int, dict[str, object]]:
    """The ``[sim.encoder1]`` .. ``[sim.encoder3]`` tables of a config file (``table`` is ``[sim]``).

    Raises
    ------
    InputError
        A table that is not one, an unknown encoder or field, a value out of range.
    """
    if not isinstance(table, Mapping):
        raise InputError(f"{source}: 'sim' must be a table")
    out: dict[int, dict[str, object]] = {}
    for name, fields in table.items():
        if name not in ("encoder1", "encoder2", "encoder3"):
            raise InputError(f"{source}: unknown table [sim.{name}] (known: encoder1, encoder2, encoder3)")
        if not isinstance(fields, Mapping):
            raise InputError(f"{source}: [sim.{name}] must be a table")
        checked_encoder(fields, f"{source}: [sim.{name}]")
        out[int(name[-1])] = dict(fields)
    return out


def encoder_set(*layers: Mapping[int, Mapping[str, object]]) -> tuple[EncoderImperfections, ...]:
    """The three encoders' imperfections, each later layer's fields over the earlier ones'."""
    merged: dict[int, dict[str, object]] = {1: {}, 2: {}, 3: {}}
    for layer in layers:
        for joint, fields in layer.items():
            merged[joint].update(fields)
    return tuple(checked_encoder(merged[j], f"encoder {j}") for j in (1, 2, 3))
