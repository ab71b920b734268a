"""Station configuration: the arm's nominal model, encoder mounting and plate.

The defaults are the manufacturer's figures (``station.md``).  A user with
another arm or plate overrides them from a TOML file::

    [station.arm]
    a0_m = -0.512

    [station.plate]
    heights_mm = [0, 40, 80]

These pydantic models are the boundary; the computation in :mod:`calibrate`
works on the numpy vectors they produce (:func:`calibrate.params.nominal_vector`).
"""

from __future__ import annotations

import math
import re
import stat
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from calibrate.errors import ConfigError, InputError


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
"""A finite number: an int or a float, never a bool, a string, NaN or infinity."""

WholeNumber = Annotated[int, Field(strict=True)]

Angle = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-360, le=360)]
"""An angle in degrees, within one turn either way."""
"""An integer: never a bool, a float or a string."""

Limits = tuple[Finite, Finite]


def _printable(v: str) -> str:
    if not v.strip() or any(not ch.isprintable() for ch in v):
        raise ValueError("must be printable text, not empty (no control characters)")
    return v.strip()


Text = Annotated[str, Field(strict=True, min_length=1, max_length=200), AfterValidator(_printable)]
"""A name or reference a certificate prints: printable text, 1 to 200 characters, never a number."""


class ArmModel(_Model):
    """Nominal link parameters, Craig's modified DH (``station.md``)."""

    alpha0_deg: Finite = Field(0.0, ge=-360, le=360)
    alpha1_deg: Finite = Field(-90.0, ge=-360, le=360)
    alpha2_deg: Finite = Field(0.0, ge=-360, le=360)
    alpha3_deg: Finite = Field(0.0, ge=-360, le=360)
    a0_m: Finite = Field(-0.51, ge=-2, le=2)
    a1_m: Finite = Field(0.0, ge=-2, le=2)
    a2_m: Finite = Field(0.31, ge=-2, le=2)
    a3_m: Finite = Field(0.15, ge=-2, le=2)
    d1_m: Finite = Field(0.10, ge=-2, le=2)
    d2_m: Finite = Field(0.02, ge=-2, le=2)
    d3_m: Finite = Field(-0.02, ge=-2, le=2)
    de_m: Finite = Field(0.0, ge=-2, le=2)
    joint_limits_deg: tuple[Limits, Limits, Limits] = (
        (-170.0, 170.0),
        (-120.0, 120.0),
        (-170.0, 170.0),
    )

    @field_validator("joint_limits_deg")
    @classmethod
    def _limits_are_ordered(cls, v: tuple[Limits, Limits, Limits]) -> tuple[Limits, Limits, Limits]:
        for j, (lo, hi) in enumerate(v, start=1):
            if not -180.0 <= lo < hi <= 180.0:
                raise ValueError(
                    f"joint {j}: limits [{lo:g}, {hi:g}] deg must be [low, high] with "
                    "-180 <= low < high <= 180"
                )
        return v

    def shoulder_m(self) -> tuple[float, float, float]:
        """The origin of frame 1 in frame 0 (on joint 1's axis; it does not move with theta_1)."""
        al = math.radians(self.alpha0_deg)
        return (self.a0_m, -math.sin(al) * self.d1_m, math.cos(al) * self.d1_m)

    def reach_m(self) -> float:
        """An upper bound of the tip's distance from :meth:`shoulder_m`, whatever the angles.

        Each link after frame 1 moves the tip by at most the length of its
        offsets, so their sum bounds the distance (triangle inequality).
        """
        return sum(abs(v) for v in (self.a1_m, self.d2_m, self.a2_m, self.d3_m, self.a3_m, self.de_m))


class EncoderMounting(_Model):
    """How each joint's encoder count maps to its angle.

    ``theta_i = wrap(zero_i + sign_i * (count_i + 1/2) * 360 / counts_per_turn)``:
    a count reads as the centre of its bin (station.md, revision 2), so
    ``zeros_deg`` is the physical mounting of each encoder.
    """

    counts_per_turn: WholeNumber = Field(1024, ge=1024, le=1024)  # the ENC3 board's encoders are 10-bit
    zeros_deg: tuple[Angle, Angle, Angle] = (-180.0, -180.0, -180.0)
    signs: tuple[WholeNumber, WholeNumber, WholeNumber] = (1, 1, 1)

    @field_validator("signs")
    @classmethod
    def _signs_are_unit(cls, v: tuple[int, int, int]) -> tuple[int, int, int]:
        if any(s not in (-1, 1) for s in v):
            raise ValueError("each sign must be +1 or -1")
        return v


class Plate(_Model):
    """The CNC-graduated plate: hole grid in the x-y plane of frame 0.

    ``hole_tolerance_m`` is how far (±, taken as a uniform distribution) each
    hole may be from where the grid puts it: the figure of the plate's own
    calibration certificate (``id``, ``certificate``).
    """

    columns: Annotated[str, Field(strict=True)] = "ABCDEFGHIJ"
    rows: WholeNumber = Field(15, gt=0, le=99)
    pitch_m: Finite = Field(0.020, gt=0, le=0.2)
    origin_x_m: Finite = -0.300  # hole A1
    origin_y_m: Finite = -0.140
    heights_mm: tuple[Finite, ...] = (0.0, 40.0, 80.0)
    hole_tolerance_m: Finite = Field(10e-6, ge=0, le=1e-3)
    id: Text | None = None  # the plate's identity (its engraved number)
    certificate: Text | None = None  # the reference of its calibration certificate
    setup: WholeNumber = Field(1, ge=1, le=1_000_000)  # its clamping: raise it by one at every re-clamp

    @field_validator("columns")
    @classmethod
    def _columns_are_letters(cls, v: str) -> str:
        if not v or not v.isascii() or not v.isalpha() or len(set(v.upper())) != len(v):
            raise ValueError("must be one or more distinct letters, like 'ABCDEFGHIJ'")
        return v.upper()

    @field_validator("heights_mm")
    @classmethod
    def _heights_are_gauge_blocks(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not v:
            raise ValueError("at least one plate height is needed, like [0, 40, 80]")
        if any(h < 0 for h in v) or len(set(v)) != len(v):
            raise ValueError("heights must be distinct and not negative (mm above the lowest plate position)")
        return v

    def volume_m(self) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
        """(x, y, z) ranges, metres, of where a tip resting on the plate can be.

        The box of the hole centres at the lowest and highest plate height,
        widened by one pitch on every side.
        """
        m = self.pitch_m
        x0, y0 = self.origin_x_m, self.origin_y_m
        x1 = x0 + (len(self.columns) - 1) * m
        y1 = y0 + (self.rows - 1) * m
        z0, z1 = min(self.heights_mm) / 1000.0, max(self.heights_mm) / 1000.0
        return ((x0 - m, x1 + m), (y0 - m, y1 + m), (z0 - m, z1 + m))


class GaugeBlocks(_Model):
    """The gauge blocks that raise the plate to its heights (``[station.gauge_blocks]``).

    ``tolerance_m`` is how far (±, uniform) a block's length may be from its
    nominal one, from the set's calibration certificate.
    """

    id: Text | None = None
    certificate: Text | None = None
    tolerance_m: Finite = Field(2e-6, ge=0)


class StationIdentity(_Model):
    """What a certificate names: the lab, the arm, how long a calibration holds
    (``[station.identity]``)."""

    lab: Text | None = None
    arm_model: Text | None = None
    arm_serial: Text | None = None
    calibration_interval_days: WholeNumber = Field(365, gt=0, le=3660)


class Environment(_Model):
    """The room (``[station.environment]``): the temperature range the arm may be
    calibrated and verified in, and the temperature a session takes when it is
    given none (°C)."""

    temperature_c: Finite | None = None
    allowed_temperature_c: tuple[Finite, Finite] = (18.0, 22.0)

    @field_validator("allowed_temperature_c")
    @classmethod
    def _range_is_ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        lo, hi = v
        if not -50.0 <= lo < hi <= 80.0:
            raise ValueError(f"[{lo:g}, {hi:g}] °C must be [low, high] with -50 <= low < high <= 80")
        return v

    @field_validator("temperature_c")
    @classmethod
    def _temperature_is_plausible(cls, v: float | None) -> float | None:
        if v is not None:
            temperature_problem(v)
        return v

    def outside(self, temperature_c: float) -> str | None:
        """Why this temperature is outside the allowed range, or None when inside."""
        lo, hi = self.allowed_temperature_c
        if lo <= temperature_c <= hi:
            return None
        return f"{temperature_c:g} °C is outside the station's allowed range {lo:g} to {hi:g} °C"


def temperature_problem(temperature_c: float) -> float:
    """``temperature_c`` when it can be a room's temperature (°C, -50 to 80), else a ValueError."""
    if isinstance(temperature_c, bool) or not isinstance(temperature_c, int | float) or not math.isfinite(temperature_c):
        raise ValueError(f"temperature {temperature_c!r} is not a finite number of °C")
    if not -50.0 <= temperature_c <= 80.0:
        raise ValueError(f"temperature {temperature_c:g} °C is not a room's temperature (-50 to 80 °C): "
                         "is it in °C?")
    return float(temperature_c)


class Tolerances(_Model):
    """How far (1 sigma) the real arm may lie from the nominal one, per parameter.

    These are the Gaussian priors of the default (maximum a posteriori) fit
    and the search spaces of the swarms.  The defaults were measured on
    simulated arms (docs/calibration.md): 5 mm on every length, 1 deg on
    every twist, 5 deg on every encoder zero.  Tighter priors (1 mm, 0.25
    deg, 1 deg) are over-confident and cost accuracy when the real arm sits
    outside them; wider ones let directions the poses do not determine run
    off.
    """

    alpha0_deg: Finite = Field(1.0, ge=1e-4, le=45)
    alpha1_deg: Finite = Field(1.0, ge=1e-4, le=45)
    alpha2_deg: Finite = Field(1.0, ge=1e-4, le=45)
    alpha3_deg: Finite = Field(1.0, ge=1e-4, le=45)
    a0_m: Finite = Field(5e-3, ge=1e-6, le=0.1)
    a1_m: Finite = Field(5e-3, ge=1e-6, le=0.1)
    a2_m: Finite = Field(5e-3, ge=1e-6, le=0.1)
    a3_m: Finite = Field(5e-3, ge=1e-6, le=0.1)
    d1_m: Finite = Field(5e-3, ge=1e-6, le=0.1)
    d2_m: Finite = Field(5e-3, ge=1e-6, le=0.1)
    d3_m: Finite = Field(5e-3, ge=1e-6, le=0.1)
    de_m: Finite = Field(5e-3, ge=1e-6, le=0.1)
    zero1_deg: Finite = Field(5.0, ge=1e-4, le=180)
    zero2_deg: Finite = Field(5.0, ge=1e-4, le=180)
    zero3_deg: Finite = Field(5.0, ge=1e-4, le=180)


class CalibrationSettings(_Model):
    """The noise model, the priors and the promotion limits of a calibration.

    ``tip_sigma_m`` is the standard uncertainty of a known tip position
    (plate holes ±10 µm, gauge blocks ±2 µm, the probe's seating): it adds
    to the joints' quantisation in every pose's covariance.
    ``max_volume_uncertainty_mm`` is the largest predicted standard
    uncertainty of the tip over the whole working volume that a calibration
    may have to be promoted (measured: benchmarks/bench_volume.py).
    ``plausible_sigmas`` is how many tolerances an estimate may lie from
    nominal before it is flagged as implausible.
    """

    tolerances: Tolerances = Tolerances()
    tip_sigma_m: Finite = Field(5e-6, ge=0, le=1e-3)
    max_volume_uncertainty_mm: Finite = Field(1.5, gt=0, le=100)
    plausible_sigmas: Finite = Field(4.0, gt=0, le=100)


class LinkExpansion(_Model):
    """Each link length's thermal expansion coefficient, ppm/K (``[station.thermal.expansion_ppm_per_k]``).

    0 (the default) leaves the length as fitted at any temperature.  Typical
    values: steel 11.5, aluminium 23.1, carbon fibre tube 0 to 2 (along its
    fibres), invar 1.2.
    """

    a0: Finite = Field(0.0, ge=-50, le=100)
    a1: Finite = Field(0.0, ge=-50, le=100)
    a2: Finite = Field(0.0, ge=-50, le=100)
    a3: Finite = Field(0.0, ge=-50, le=100)
    d1: Finite = Field(0.0, ge=-50, le=100)
    d2: Finite = Field(0.0, ge=-50, le=100)
    d3: Finite = Field(0.0, ge=-50, le=100)
    de: Finite = Field(0.0, ge=-50, le=100)

    def vector(self) -> tuple[float, ...]:
        """The coefficients (ppm/K) in the order a0..a3, d1..d3, de (the lengths of PARAM_NAMES)."""
        return (self.a0, self.a1, self.a2, self.a3, self.d1, self.d2, self.d3, self.de)


class Thermal(_Model):
    """How the arm's links grow with temperature (``[station.thermal]``).

    Every length is referred to ``reference_c``: a pose taken in a session at
    ``T`` °C saw each length ``l`` as ``l (1 + c (T - reference_c))``, and the
    fit takes that out (:func:`calibrate.thermal.reference_targets_m`).  A
    session without a temperature is taken at the reference.
    """

    reference_c: Finite = Field(20.0, ge=-50, le=80)
    expansion_ppm_per_k: LinkExpansion = LinkExpansion()


DEFAULT_PROBE_ID = "standard"


class Probe(_Model):
    """The probe in use: its id and nominal length along the last link.

    Each capture session records it; a fit takes the poses of the probe in
    use only, and the nightly job verifies with it.  ``length_m`` None: the
    arm's ``a3_m`` (the probe the nominal arm was drawn with).
    """

    id: Annotated[str, Field(strict=True, min_length=1, max_length=64)] = DEFAULT_PROBE_ID
    length_m: Finite | None = Field(None, gt=0)

    def nominal_length_m(self, arm: ArmModel) -> float:
        return float(arm.a3_m if self.length_m is None else self.length_m)


class StationConfig(_Model):
    """Everything the software knows about the station."""

    arm: ArmModel = ArmModel()
    encoders: EncoderMounting = EncoderMounting()
    plate: Plate = Plate()
    calibration: CalibrationSettings = CalibrationSettings()
    probe: Probe = Probe()
    identity: StationIdentity = StationIdentity()
    gauge_blocks: GaugeBlocks = GaugeBlocks()
    environment: Environment = Environment()
    thermal: Thermal = Thermal()

    @model_validator(mode="after")
    def _plate_within_reach(self) -> StationConfig:
        p = self.plate
        for label in (f"{p.columns[0]}1", f"{p.columns[-1]}1", f"{p.columns[0]}{p.rows}", f"{p.columns[-1]}{p.rows}"):
            for h in (min(p.heights_mm), max(p.heights_mm)):
                why = reach_problem(self, plate_hole(p, label, h).position_m)
                if why:
                    raise ValueError(f"plate hole {label} at {h:g} mm {why}: check the plate origin and the arm")
        return self


@dataclass(frozen=True)
class PlateHole:
    """A hole of the plate at one height: its label and centre in frame 0."""

    label: str
    height_mm: float
    x_m: float
    y_m: float
    z_m: float

    @property
    def position_m(self) -> tuple[float, float, float]:
        return (self.x_m, self.y_m, self.z_m)


_HOLE_RE = re.compile(r"^\s*([A-Za-z])\s*([0-9]{1,3})\s*$", re.ASCII)


def plate_hole(plate: Plate, label: str, height_mm: float) -> PlateHole:
    """Return the hole named ``label`` (e.g. ``"C7"``) at ``height_mm``.

    Raises
    ------
    InputError
        When the label is not a hole of the plate or the height is not one
        the gauge blocks give.
    """
    m = _HOLE_RE.match(str(label))
    if not m:
        raise InputError(
            f"hole {label!r} is not a plate label (a column {plate.columns[0]}..{plate.columns[-1]} "
            f"and a row 1..{plate.rows}, like C7)"
        )
    col, row = m.group(1).upper(), int(m.group(2))
    if col not in plate.columns or not 1 <= row <= plate.rows:
        raise InputError(
            f"hole {label!r} is not on the plate (columns {plate.columns[0]}..{plate.columns[-1]}, "
            f"rows 1..{plate.rows})"
        )
    h = float(height_mm)
    if not any(abs(h - allowed) < 1e-9 for allowed in plate.heights_mm):
        allowed_txt = ", ".join(f"{a:g}" for a in plate.heights_mm)
        raise InputError(f"height {height_mm!r} mm is not a plate height (allowed: {allowed_txt} mm)")
    ci = plate.columns.index(col)
    return PlateHole(
        label=f"{col}{row}",
        height_mm=h,
        x_m=plate.origin_x_m + ci * plate.pitch_m,
        y_m=plate.origin_y_m + (row - 1) * plate.pitch_m,
        z_m=h / 1000.0,
    )


REACH_MARGIN_M = 0.005
"""How far beyond :meth:`ArmModel.reach_m` a target may be (the nominal arm is not the true one)."""


def reach_problem(station: StationConfig, xyz_m: tuple[float, float, float]) -> str | None:
    """Why the tip cannot be at ``xyz_m`` (frame 0, metres), or None when it can be reached."""
    if not all(math.isfinite(v) for v in xyz_m):
        return "is not a finite position"
    d = math.dist(xyz_m, station.arm.shoulder_m())
    reach = station.arm.reach_m()
    if d > reach + REACH_MARGIN_M:
        return f"is {d:.3g} m from the arm's shoulder, beyond its reach of {reach:.3g} m"
    return None


def _plate_problem(station: StationConfig, xyz_m: tuple[float, float, float]) -> str | None:
    box = station.plate.volume_m()
    if all(lo <= v <= hi for v, (lo, hi) in zip(xyz_m, box)):
        return None
    ranges = ", ".join(f"{a} {lo:.3g}..{hi:.3g}" for a, (lo, hi) in zip("xyz", box))
    return f"is not on the plate ({ranges} m)"


def target_problem(station: StationConfig, xyz_m: tuple[float, float, float]) -> str | None:
    """Why ``xyz_m`` cannot be where the tip rested, or None when it can.

    A target must be finite, within the arm's reach and on the plate (the
    box of :meth:`Plate.volume_m`).  When the numbers divided by 1000 would
    pass, the message says they look like millimetres.
    """
    why = [w for w in (reach_problem(station, xyz_m), _plate_problem(station, xyz_m)) if w]
    if not why:
        return None
    text = " and ".join(dict.fromkeys(why))
    if all(math.isfinite(v) for v in xyz_m):
        as_m = (xyz_m[0] / 1000.0, xyz_m[1] / 1000.0, xyz_m[2] / 1000.0)
        if reach_problem(station, as_m) is None and _plate_problem(station, as_m) is None:
            text += (
                "; these look like millimetres: x_m,y_m,z_m are metres "
                f"({', '.join(f'{v:g}' for v in as_m)})"
            )
    return text


def all_holes(plate: Plate, height_mm: float) -> list[PlateHole]:
    """Every hole of the plate at one height, A1 first, row by row."""
    return [
        plate_hole(plate, f"{c}{r}", height_mm)
        for r in range(1, plate.rows + 1)
        for c in plate.columns
    ]


def plate_centre_xy_m(plate: Plate) -> tuple[float, float]:
    """The centre (x, y) of the plate's holes in frame 0, metres: what a re-clamped plate turns about."""
    holes = all_holes(plate, plate.heights_mm[0])
    return (sum(h.x_m for h in holes) / len(holes), sum(h.y_m for h in holes) / len(holes))


def allowed_range(model: type[BaseModel], loc: tuple[Any, ...] | list[Any]) -> str | None:
    """The physical range of the field at ``loc`` in ``model``, in words (``0 < x <= 10``), or None.

    Read from the field's own bounds (``gt``, ``ge``, ``lt``, ``le``), so the
    message and the check cannot disagree.
    """
    import annotated_types as at

    current: Any = model
    info = None
    for part in loc:
        fields = getattr(current, "model_fields", None)
        if not fields or part not in fields:
            break
        info = fields[part]
        current = info.annotation
    if info is None:
        return None
    low = high = None
    for meta in info.metadata:
        if isinstance(meta, at.Gt):
            low = f"{meta.gt:g} <"
        elif isinstance(meta, at.Ge):
            low = f"{meta.ge:g} <="
        elif isinstance(meta, at.Lt):
            high = f"< {meta.lt:g}"
        elif isinstance(meta, at.Le):
            high = f"<= {meta.le:g}"
    if low is None and high is None:
        return None
    name = str(loc[-1])
    return " ".join(p for p in (low, name, high) if p)


_RANGE_ERRORS = frozenset({"greater_than", "greater_than_equal", "less_than", "less_than_equal"})


def validation_message(err: ValidationError, model: type[BaseModel], prefix: tuple[str, ...] = ()) -> tuple[str, str]:
    """``(dotted field name, what is wrong)`` for the first error, with the allowed range when one is broken."""
    first = err.errors()[0]
    loc = tuple(first["loc"])
    msg = str(first["msg"])
    if first.get("type") in _RANGE_ERRORS:
        rng = allowed_range(model, loc)
        if rng:
            msg = f"{msg} (allowed: {rng})"
    return ".".join([*prefix, *(str(p) for p in loc)]), msg


def _format_validation_error(err: ValidationError, source: str) -> str:
    loc, msg = validation_message(err, StationConfig, ("station",))
    return f"{source}: invalid field '{loc}': {msg}"


def station_from_mapping(data: dict[str, Any], source: str = "configuration") -> StationConfig:
    """Build a :class:`StationConfig` from the ``[station]`` table of a TOML file."""
    try:
        return StationConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_validation_error(err, source)) from err


MAX_CONFIG_BYTES = 1 << 20
"""The largest configuration file read (a station's is a few kB)."""

CONFIG_TABLES = ("armcal", "station", "verification", "nightly", "sim", "artefacts")
"""The top-level tables of a configuration file; any other is refused (a misspelling). ``[sim]``
is the simulated board's (``armcal sim`` reads and checks it; other commands leave it alone)."""


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML configuration file, as a clear error when it cannot be read."""
    p = Path(path)
    try:
        st = p.stat()
        if stat.S_ISREG(st.st_mode) and st.st_size > MAX_CONFIG_BYTES:
            raise ConfigError(f"configuration file {p} has {st.st_size} bytes; a station's configuration "
                              f"is at most {MAX_CONFIG_BYTES}")
        if not stat.S_ISREG(st.st_mode) and not stat.S_ISDIR(st.st_mode):
            raise ConfigError(f"configuration file {p} is not a regular file (a device or a pipe?)")
        with p.open("rb") as fh:
            raw = fh.read(MAX_CONFIG_BYTES + 1)
        if len(raw) > MAX_CONFIG_BYTES:
            raise ConfigError(f"configuration file {p} is more than {MAX_CONFIG_BYTES} bytes")
        data = tomllib.loads(raw.decode("utf-8"))
    except RecursionError as err:
        raise ConfigError(f"configuration file {p} nests arrays or tables too deeply to be a configuration") from err
    except FileNotFoundError as err:
        raise ConfigError(f"configuration file {p} does not exist") from err
    except IsADirectoryError as err:
        raise ConfigError(f"configuration file {p} is a directory") from err
    except OSError as err:
        raise ConfigError(f"configuration file {p} cannot be read: {err.strerror}") from err
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"configuration file {p} is not UTF-8 text (byte {err.start}); TOML files are UTF-8"
        ) from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"configuration file {p} is not valid TOML: {err}") from err
    unknown = [k for k in data if k not in CONFIG_TABLES]
    if unknown:
        raise ConfigError(
            f"configuration file {p}: unknown table or key '{unknown[0]}' "
            f"(known: {', '.join(f'[{t}]' for t in CONFIG_TABLES)})"
        )
    return data
