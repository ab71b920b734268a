"""The library's remedies (:class:`calibrate.errors.Remedy`) in the command line's words: its flags.

The library says what a person can do in its own words; the CLI says it with
the flag that does it, here and nowhere else.
"""

from __future__ import annotations

from calibrate.errors import ArmcalError, Remedy

CLI_REMEDIES: dict[Remedy, str] = {
    Remedy.FORCE: "give --force to store it anyway (recorded as forced)",
    Remedy.SOCKET: "or give another --socket",
    Remedy.PORT: "give --port, ARMCAL_PORT or 'port' in the [armcal] table",
    Remedy.CONFIG: "or give --config FILE",
    Remedy.SETTLE_TOLERANCE: "if the arm was still and a reading flickers by more than the settle tolerance, "
                             "raise settle_tolerance_counts in the [armcal] table of the station config "
                             "(or start armcal serve with a larger --settle-tolerance)",
    Remedy.VERIFICATION_POSES: "capture or import verification poses first "
                               "(armcal capture --verify, armcal import --verify FILE.csv)",
    Remedy.RELEASE_REASON: "or give --reason TEXT to release it all the same (kept in the audit trail)",
    Remedy.OVERRIDE_REVOCATION: "or give --override-revocation and --reason TEXT to release it again (kept in the "
                                "audit trail)",
}


def worded(err: ArmcalError) -> str:
    """The error's message with its remedy in the command line's words."""
    return err.worded(CLI_REMEDIES)
