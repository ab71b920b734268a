"""The faults the simulated board can inject, and the soak-run rate spec.

A fault is asked for on demand (``SimulatedBoard.inject(Fault.X, ...)``) or,
for the per-frame kinds, drawn at random with a fixed probability per frame
(:func:`parse_fault_rates`, ``armcal sim --faults bitflip=0.01,garbage=0.01``).
Both use the board's seeded generator, so a run is reproducible.
"""

from __future__ import annotations

from enum import Enum

from calibrate.errors import InputError


class Fault(str, Enum):
    """Every fault the board can inject (values are the control-protocol names)."""

    BIT_FLIP = "bit_flip"
    DROP_BYTES = "drop_bytes"
    GARBAGE = "garbage"
    LOSE_ACK = "lose_ack"
    ENCODER_STATUS = "encoder_status"
    RESET = "reset"
    UNPLUG = "unplug"
    STALL = "stall"
    JITTER = "jitter"
    OVERRUN = "overrun"


ENCODER_FLAGS: tuple[str, ...] = (
    "ocf", "cof", "lin", "magnet_range", "parity", "mag_inc", "mag_dec",
)
"""Encoder status faults: the five that make a position invalid, then the two warnings."""

_ALIASES = {
    "bitflip": Fault.BIT_FLIP,
    "flip": Fault.BIT_FLIP,
    "drop": Fault.DROP_BYTES,
    "dropbytes": Fault.DROP_BYTES,
    "lostack": Fault.LOSE_ACK,
    "loseack": Fault.LOSE_ACK,
    "status": Fault.ENCODER_STATUS,
    "encoder": Fault.ENCODER_STATUS,
    "boot": Fault.RESET,
}

RATE_FAULTS: tuple[Fault, ...] = (
    Fault.BIT_FLIP,
    Fault.DROP_BYTES,
    Fault.GARBAGE,
    Fault.LOSE_ACK,
    Fault.ENCODER_STATUS,
    Fault.OVERRUN,
    Fault.RESET,
)
"""Faults that can be drawn at random per frame (LOSE_ACK: per answer)."""


def fault_from_name(name: str | Fault) -> Fault:
    """The :class:`Fault` for a name such as ``"bit_flip"``, ``"bitflip"`` or ``"unplug"``.

    Raises
    ------
    InputError
        When the name is not a fault.
    """
    if isinstance(name, Fault):
        return name
    key = str(name).strip().lower().replace("-", "_")
    try:
        return Fault(key)
    except ValueError:
        pass
    fault = _ALIASES.get(key.replace("_", ""))
    if fault is None:
        known = ", ".join(f.value for f in Fault)
        raise InputError(f"unknown fault {name!r} (known: {known})")
    return fault


def parse_fault_rates(spec: str) -> tuple[dict[Fault, float], int | None]:
    """Parse a soak-run fault spec such as ``"bitflip=0.01,garbage=0.01,jitter=1"``.

    Parameters
    ----------
    spec : str
        Comma-separated ``name=value`` items.  For the per-frame faults
        (:data:`RATE_FAULTS`) the value is a probability per frame in [0, 1];
        ``jitter=N`` sets a constant count jitter of +-N counts.

    Returns
    -------
    rates : dict of Fault to float
        Probability per frame of each per-frame fault.
    jitter_counts : int or None
        Count jitter, None when the spec does not set it.

    Raises
    ------
    InputError
        On an unknown name, a malformed item or a value out of range.
    """
    rates: dict[Fault, float] = {}
    jitter: int | None = None
    for item in (part.strip() for part in spec.split(",")):
        if not item:
            continue
        name, sep, value = item.partition("=")
        if not sep:
            raise InputError(f"fault spec item {item!r} is not name=value")
        fault = fault_from_name(name)
        try:
            number = float(value)
        except ValueError as err:
            raise InputError(f"fault spec item {item!r}: {value!r} is not a number") from err
        if fault is Fault.JITTER:
            if number < 0 or number != int(number) or number > 512:
                raise InputError(f"fault spec item {item!r}: jitter is a whole number of counts 0..512")
            jitter = int(number)
            continue
        if fault not in RATE_FAULTS:
            per_frame = ", ".join(f.value for f in RATE_FAULTS)
            raise InputError(
                f"fault {fault.value!r} cannot be drawn per frame (per-frame faults: {per_frame}, "
                f"plus jitter=N); inject it with armcal sim-ctl instead"
            )
        if not 0.0 <= number <= 1.0:
            raise InputError(f"fault spec item {item!r}: a rate is a probability in [0, 1]")
        rates[fault] = number
    return rates, jitter
