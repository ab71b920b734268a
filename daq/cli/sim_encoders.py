"""``armcal sim --encoder JOINT:KEY=VALUE,...``: one encoder's imperfections from the command line.

Pure: a spec string in, the fields of
:class:`firmware_sim.encoders.EncoderImperfections` out (numbers read as
every other flag's are, ASCII digits only).  The config file's
``[sim.encoder1]`` .. ``[sim.encoder3]`` tables are read by
:func:`firmware_sim.encoders.encoders_from_config`; a flag's fields go over
the file's.
"""

from __future__ import annotations

from calibrate.errors import InputError
from daq.numbers import parse_float

SHORT_KEYS = {
    "flicker": "flicker_fraction",
    "cof": "cof_fraction",
    "lin": "lin_fraction",
    "eccentricity": "eccentricity_mm",
}
"""Short names a flag may use for the fields of the same meaning."""

ENCODER_HELP = (
    "one encoder's imperfections, JOINT:KEY=VALUE,... with JOINT 1..3 (the base is 1); keys: "
    "h1=AMP_DEG@PHASE_DEG and h2=... (the INL's first and second harmonics), eccentricity_mm, "
    "eccentricity_phase_deg, flicker (fraction of samples reading the neighbouring count), "
    "field=ok|weak|strong|out_of_range (MagDEC, MagINC, both), cof, lin (fractions of samples); "
    "e.g. --encoder 2:field=weak --encoder 1:h1=0.4@30,flicker=0.2 (repeatable; over the config's "
    "[sim.encoderN] tables)"
)


def _number(text: str, where: str, key: str) -> float:
    try:
        return parse_float(text.strip())
    except ValueError as err:
        raise InputError(f"{where}: {key}: {err}") from err


def _fields(body: str, where: str) -> dict[str, object]:
    fields: dict[str, object] = {}
    harmonics: dict[int, dict[str, object]] = {}
    for item in (part.strip() for part in body.split(",")):
        key, sep, value = item.partition("=")
        key = key.strip().lower()
        if not sep or not key:
            raise InputError(f"{where}: item {item!r} is not key=value")
        if key in ("h1", "h2"):
            amplitude, _, phase = value.partition("@")
            order = int(key[1])
            harmonics[order] = {"order": order, "amplitude_deg": _number(amplitude, where, key),
                                "phase_deg": _number(phase or "0", where, key)}
        elif key == "field":
            fields[key] = value.strip()
        else:
            fields[SHORT_KEYS.get(key, key)] = _number(value, where, key)
    if harmonics:
        fields["harmonics"] = [harmonics[k] for k in sorted(harmonics)]
    return fields


def parse_encoder_spec(spec: str) -> tuple[int, dict[str, object]]:
    """Parse ``"2:field=weak"`` or ``"1:h1=0.4@30,h2=0.1,flicker=0.2"``.

    Returns
    -------
    joint : int
        The encoder, 1..3.
    fields : dict
        The fields the spec sets, checked
        (:func:`firmware_sim.encoders.checked_encoder`).

    Raises
    ------
    InputError
        A malformed spec, an unknown key or a value out of range.
    """
    from firmware_sim.encoders import checked_encoder

    joint_text, sep, body = spec.partition(":")
    if not sep or joint_text.strip() not in ("1", "2", "3") or not body.strip():
        raise InputError(f"--encoder {spec!r}: give JOINT:KEY=VALUE,... with JOINT 1, 2 or 3, e.g. 2:field=weak")
    where = f"--encoder {spec!r}"
    fields = _fields(body, where)
    checked_encoder(fields, where)
    return int(joint_text), fields
