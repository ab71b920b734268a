"""The names of the kinematic parameters, the parameter sets and the identification methods.

Plain tuples, without numpy: what a command line offers as choices and what a
stored record names, known before any arithmetic is loaded.
:mod:`calibrate.params` builds the vectors on them.
"""

from __future__ import annotations

PARAM_NAMES: tuple[str, ...] = (
    "alpha0", "alpha1", "alpha2", "alpha3",
    "a0", "a1", "a2", "a3",
    "d1", "d2", "d3", "de",
    "zero1", "zero2", "zero3",
)
PARAM_UNITS: tuple[str, ...] = ("deg",) * 4 + ("m",) * 8 + ("deg",) * 3

PARAM_SETS: dict[str, tuple[str, ...]] = {
    "paper12": PARAM_NAMES[:12],
    "full": PARAM_NAMES,
}

METHODS: tuple[str, ...] = ("lm", "pso", "ga", "qpso", "sapso")
"""The identification methods a fit may be asked for (:func:`calibrate.fit.run_calibration`)."""
