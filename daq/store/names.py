"""Names the store's rows carry, without sqlite or numpy: a command line offers them as choices
and checks them before it loads the store."""

from __future__ import annotations

PURPOSES = ("calibration", "verification")
"""What a pose is stored for: fits use the calibration poses, verification the others."""

SIMULATED_SERIAL_PREFIX = "SIM"
"""A board serial (stored with each capture session) starting with this is the simulated board's:
its data are marked SIMULATED."""

EXPORT_FORMATS = ("json", "csv")
"""The formats a calibration's parameters are exported in (:func:`daq.store.export.export_calibration`)."""
