"""The maximum permissible errors a verification is judged by: the ``[verification]`` table.

A configuration model, apart from the numeric tests of :mod:`calibrate.verification`
so that reading the settings loads no arithmetic.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from calibrate.station import Finite, Text

if TYPE_CHECKING:
    import numpy as np


class VerificationConfig(BaseModel):
    """The ``[verification]`` table of the configuration file: the MPEs.

    ``MPE_E(length) = length_a_mm + length_mm / length_k`` (mm) and
    ``MPE_L = articulation_mm``.  The defaults are chosen from simulated arms
    of this station (docs/verification.md): a good calibration passes with
    room, the nominal arm fails.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    length_a_mm: Finite = Field(3.5, gt=0)
    length_k: Finite = Field(500.0, gt=0)
    articulation_mm: Finite = Field(4.0, gt=0)
    guard_band: bool = Field(False, strict=True)  # subtract the test's expanded uncertainty from each MPE
    # where the MPEs come from: the arm manufacturer's specification (named by
    # mpe_reference), or stated by the user (armcal's defaults are: chosen on simulated arms)
    mpe_source: Literal["manufacturer", "user"] = "user"
    mpe_reference: Text | None = None

    @model_validator(mode="after")
    def _a_specification_is_named(self) -> VerificationConfig:
        if self.mpe_source == "manufacturer" and self.mpe_reference is None:
            raise ValueError("mpe_source 'manufacturer' needs mpe_reference: the specification the MPEs "
                             "are taken from (document, revision)")
        return self

    def mpe_source_words(self) -> str:
        """Where the MPEs come from, in a certificate's words."""
        if self.mpe_source == "manufacturer":
            return f"the manufacturer's specification ({self.mpe_reference})"
        if self.mpe_reference is not None:
            return f"user stated ({self.mpe_reference}); not a manufacturer's specification"
        if (self.length_a_mm, self.length_k, self.articulation_mm) == (3.5, 500.0, 4.0):
            return ("user stated: armcal's defaults, chosen on simulated arms of this station; "
                    "not a manufacturer's specification")
        return "user stated; not a manufacturer's specification"

    def mpe_e_mm(self, length_mm: np.ndarray | float) -> np.ndarray:
        """MPE of the length error (mm) at a nominal length (mm)."""
        import numpy as np

        return self.length_a_mm + np.asarray(length_mm, float) / self.length_k
