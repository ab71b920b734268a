"""The faults the simulated board can inject, and the soak-run rate spec.

A fault is asked for on demand (``SimulatedBoard.inject(Fault.X, ...)``) or,
for the per-frame kinds, drawn at random with a fixed probability per frame
(:func:`parse_fault_rates`, ``armcal sim --faults bitflip=0.01,garbage=0.01``).
Both use the board's seeded generator, so a run is reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from armcal.errors import InputError
from daq.enc3.codec import BootReason


class Fault(StrEnum):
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


@dataclass(frozen=True)
class FaultParams:
    """An injected fault's parameters, checked (:func:`fault_params`); those a kind does not use
    keep their defaults."""

    count: int = 1  # frames, answers or samples it affects
    joint: int = 0  # encoder_status: which encoder
    flag: str = "ocf"  # encoder_status: which status fault
    counts: int = 1  # jitter: ±counts
    reason: BootReason = BootReason.WATCHDOG  # reset: what BOOT says
    seconds: float = 0.0  # unplug, stall: how long


def _number(fault: Fault, params: dict[str, Any], key: str, default: float,
            lo: float, hi: float, whole: bool) -> Any:
    value = params.pop(key, default)
    try:
        num = float(value)
    except (TypeError, ValueError) as err:
        raise InputError(f"{fault.value}: {key} must be a number, not {value!r}") from err
    if not lo <= num <= hi or (whole and num != int(num)):
        what = "a whole number" if whole else "a number"
        raise InputError(f"{fault.value}: {key} must be {what} in [{lo:g}, {hi:g}], not {value!r}")
    return int(num) if whole else num


def fault_params(fault: Fault, params: dict[str, Any]) -> FaultParams:
    """Check and complete the parameters of a fault to inject.

    Parameters
    ----------
    fault : Fault
    params : dict
        ``count`` (BIT_FLIP, DROP_BYTES, GARBAGE, LOSE_ACK, OVERRUN,
        ENCODER_STATUS; default 1), ``joint`` (0..2, default 0) and ``flag``
        (one of :data:`ENCODER_FLAGS`, default ``"ocf"``) for ENCODER_STATUS,
        ``reason`` (BootReason, its name or number; default watchdog) for
        RESET, ``seconds`` for UNPLUG (default 2) and STALL (default 3),
        ``counts`` for JITTER (default 1).

    Returns
    -------
    FaultParams
        Every parameter of that fault, with its default where not given.

    Raises
    ------
    InputError
        A parameter out of range, of the wrong type, or unknown for that fault.
    """
    args = dict(params)
    if fault in (Fault.BIT_FLIP, Fault.DROP_BYTES, Fault.GARBAGE, Fault.LOSE_ACK, Fault.OVERRUN):
        out = FaultParams(count=_number(fault, args, "count", 1, 1, 65535 if fault is Fault.OVERRUN else 1e6, True))
    elif fault is Fault.ENCODER_STATUS:
        joint = _number(fault, args, "joint", 0, 0, 2, True)
        count = _number(fault, args, "count", 1, 1, 1e6, True)
        flag = str(args.pop("flag", "ocf")).lower()
        if flag not in ENCODER_FLAGS:
            raise InputError(f"encoder_status: flag must be one of {', '.join(ENCODER_FLAGS)}, not {flag!r}")
        out = FaultParams(joint=joint, count=count, flag=flag)
    elif fault is Fault.JITTER:
        out = FaultParams(counts=_number(fault, args, "counts", 1, 0, 512, True))
    elif fault is Fault.RESET:
        value = args.pop("reason", BootReason.WATCHDOG)
        try:
            out = FaultParams(reason=BootReason[value.upper()] if isinstance(value, str) else BootReason(int(value)))
        except (KeyError, ValueError, TypeError) as err:
            names = ", ".join(r.name.lower() for r in BootReason)
            raise InputError(f"reset: reason must be one of {names} (or 0..2), not {value!r}") from err
    else:  # UNPLUG, STALL
        out = FaultParams(seconds=_number(fault, args, "seconds", 2.0 if fault is Fault.UNPLUG else 3.0, 0.0, 3600.0,
                                          False))
    if args:
        raise InputError(f"{fault.value}: unknown parameter(s) {', '.join(sorted(args))}")
    return out
