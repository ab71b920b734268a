"""The arm as a measuring machine: one frozen model from counts to the tip.

:class:`ArmModel` holds a parameter vector and the encoder mounting and is
the one path from encoder counts to joint angles, tip positions, their
Jacobians and their uncertainties.  Every part of armcal that turns counts
into a position (prediction, capture checks, the daemon's readings, the
nightly job, the report) goes through it::

    arm = ArmModel.nominal(station)            # or ArmModel.of(params15, station)
    arm.tip_m([512, 300, 700])                 # (3,) metres
    arm.tip_m(counts)                          # (N, 3)
    arm.tip_uncertainty_m(counts, covariance)  # (N, 3) 1-sigma per axis

A count stands for the centre of its bin (station.md, revision 2):
``theta_i = wrap(zero_i + sign_i * (count_i + 1/2) * 360 / counts_per_turn)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrate.encoder_model import EncoderTerms, terms_jacobian
from calibrate.jacobian import joint_space_jacobian
from calibrate.kinematics import (
    angles_to_counts,
    counts_to_angles_deg,
    encoder_angles_deg,
    forward_kinematics_m,
    wrap_deg,
)
from calibrate.params import N_PARAMS, ZERO, nominal_vector, tolerance_vector
from calibrate.station import StationConfig


def quantisation_sigma_deg(counts_per_turn: int) -> float:
    """Standard deviation (deg) of a joint angle read from a truncated count.

    The shaft is uniformly anywhere in the count's bin, and the bin's centre
    is read: ``sigma_q = (360 / counts_per_turn) / sqrt(12)``.
    """
    return 360.0 / counts_per_turn / np.sqrt(12.0)


@dataclass(frozen=True)
class ArmModel:
    """A parameter vector (deg and m, ``PARAM_NAMES`` order) with its encoders.

    The encoder zeros are ``params[12:15]``; ``encoder`` the encoders' own angle error
    (:class:`calibrate.encoder_model.EncoderTerms`) a calibration found, added to each joint
    angle read (None: the encoders read exactly).
    """

    params: np.ndarray
    signs: tuple[int, int, int] = (1, 1, 1)
    counts_per_turn: int = 1024
    encoder: EncoderTerms | None = None

    def __post_init__(self) -> None:
        p = np.array(self.params, dtype=float).reshape(N_PARAMS)
        p.setflags(write=False)
        object.__setattr__(self, "params", p)
        object.__setattr__(self, "signs", tuple(int(s) for s in self.signs))

    @classmethod
    def of(cls, params15, station: StationConfig, encoder: EncoderTerms | None = None) -> ArmModel:
        """The arm ``params15`` with the station's encoder signs and resolution (and the
        encoder terms of its calibration, if any)."""
        enc = station.encoders
        terms = encoder if encoder is not None and encoder.terms else None
        return cls(np.asarray(params15, float), enc.signs, enc.counts_per_turn, terms)

    @classmethod
    def nominal(cls, station: StationConfig) -> ArmModel:
        """The station's nominal arm."""
        return cls.of(nominal_vector(station), station)

    @property
    def zeros_deg(self) -> np.ndarray:
        return self.params[ZERO]

    @property
    def sigma_q_deg(self) -> float:
        """Quantisation standard deviation of each joint angle (deg)."""
        return quantisation_sigma_deg(self.counts_per_turn)

    @staticmethod
    def _counts(counts) -> tuple[np.ndarray, bool]:
        c = np.asarray(counts, dtype=float)
        return c.reshape(-1, 3), c.ndim == 1

    def angles_deg(self, counts) -> np.ndarray:
        """Joint angles (deg, wrapped) of counts (3,) or (N, 3)."""
        c, single = self._counts(counts)
        a = counts_to_angles_deg(c, self.zeros_deg, self.signs, self.counts_per_turn)
        if self.encoder is not None:
            a = wrap_deg(a + self.encoder.correction_deg(encoder_angles_deg(c, self.signs, self.counts_per_turn)))
        return a[0] if single else a

    def counts_of(self, angles_deg) -> np.ndarray:
        """The counts (int) the encoders read at joint angles, truncated as the chip does."""
        a = np.asarray(angles_deg, dtype=float)
        target = a.reshape(-1, 3)
        if self.encoder is not None:  # the encoder angle whose corrected reading is the angle
            enc = wrap_deg(target - self.zeros_deg)
            for _ in range(4):  # a contraction: the terms' slope is below 0.02 (1 deg at most)
                enc = wrap_deg(target - self.zeros_deg - self.encoder.correction_deg(enc))
            target = self.zeros_deg + enc
        c = angles_to_counts(target, self.zeros_deg, self.signs, self.counts_per_turn)
        return c[0] if a.ndim == 1 else c

    def tip_m(self, counts) -> np.ndarray:
        """Tip position(s) in frame 0, metres: (3,) for one reading, (N, 3) for several."""
        c, single = self._counts(counts)
        tip = forward_kinematics_m(self.params, self.angles_deg(c))
        return tip[0] if single else tip

    def tip_from_angles_m(self, angles_deg) -> np.ndarray:
        """Tip position(s) (m) from joint angles (deg), (3,) or (N, 3)."""
        a = np.asarray(angles_deg, dtype=float)
        tip = forward_kinematics_m(self.params, a.reshape(-1, 3))
        return tip[0] if a.ndim == 1 else tip

    def jacobian(self, counts) -> np.ndarray:
        """(N, 3, 15) d tip / d parameter (m per deg or m per m) at each reading.

        The encoder-zero columns are also d tip / d theta_i (m per deg).
        """
        c, _ = self._counts(counts)
        return joint_space_jacobian(self.params, self.angles_deg(c))

    def terms_jacobian(self, counts, jac: np.ndarray | None = None) -> np.ndarray:
        """(N, 3, 2m) d tip / d encoder-term coefficient (m per deg) at each reading (m = 0
        without terms)."""
        c, _ = self._counts(counts)
        if self.encoder is None:
            return np.zeros((len(c), 3, 0))
        enc = encoder_angles_deg(c, self.signs, self.counts_per_turn)
        return terms_jacobian(self.params, self.angles_deg(c), enc, self.encoder.terms,
                              self.jacobian(c) if jac is None else jac)

    def model_jacobian(self, counts) -> np.ndarray:
        """(N, 3, 15 + 2m) d tip / d every fitted value at each reading: the 15 parameters' columns
        (:meth:`jacobian`), then the encoder terms' (:meth:`terms_jacobian`); the columns that
        :meth:`model_covariance` orders its rows by."""
        c, _ = self._counts(counts)
        jac = self.jacobian(c)
        return jac if self.encoder is None else np.concatenate([jac, self.terms_jacobian(c, jac)], axis=2)

    def model_covariance(self, covariance15) -> np.ndarray:
        """(15 + 2m, 15 + 2m) the covariance of every fitted value: the 15 parameters'
        ``covariance15`` (deg and m) with the encoder terms' and their cross-covariance."""
        cov = np.asarray(covariance15, dtype=float)
        return cov if self.encoder is None else self.encoder.joint_covariance(cov)

    def jacobian_at_angles(self, angles_deg) -> np.ndarray:
        """As :meth:`jacobian`, at joint angles (deg, (N, 3))."""
        return joint_space_jacobian(self.params, np.asarray(angles_deg, float).reshape(-1, 3))

    def quantisation_covariance_m2(self, counts=None, jac: np.ndarray | None = None) -> np.ndarray:
        """(N, 3, 3) covariance (m^2) of each tip from its joints' quantisation,
        ``J_theta (sigma_q^2 I) J_theta^T`` (independent, uniform in each bin)."""
        jac = self.jacobian(counts) if jac is None else jac
        jt = jac[:, :, ZERO]
        return self.sigma_q_deg**2 * np.einsum("nij,nkj->nik", jt, jt)

    def tip_covariance_m2(self, counts, covariance15=None, quantisation: bool = True,
                          jac: np.ndarray | None = None) -> np.ndarray:
        """(N, 3, 3) covariance (m^2) of each predicted tip: the parameter
        covariance (deg and m, 15x15) carried through ``J C J^T``, plus the
        reading's own quantisation when ``quantisation``."""
        jac = self.jacobian(counts) if jac is None else jac
        out = np.zeros((jac.shape[0], 3, 3))
        if covariance15 is not None:
            cov = np.asarray(covariance15, dtype=float)
            full = jac
            if self.encoder is not None and counts is not None:  # the terms' share, with their correlations
                full = np.concatenate([jac, self.terms_jacobian(counts, jac)], axis=2)
                cov = self.model_covariance(cov)
            out += np.einsum("nip,pq,nkq->nik", full, cov, full)
        if quantisation:
            out += self.quantisation_covariance_m2(jac=jac)
        return out

    def tip_uncertainty_m(self, counts, covariance15=None, quantisation: bool = True) -> np.ndarray:
        """1-sigma (k = 1) uncertainty per axis (N, 3) or (3,), metres, of the
        predicted tip: parameter covariance plus (by default) quantisation."""
        c, single = self._counts(counts)
        var = np.diagonal(self.tip_covariance_m2(c, covariance15, quantisation), axis1=1, axis2=2)
        u = np.sqrt(np.maximum(var, 0.0))
        return u[0] if single else u


def prior_covariance(station: StationConfig) -> np.ndarray:
    """The nominal arm's parameter covariance (deg and m, 15x15): the prior,
    ``diag(tolerance^2)`` of the station's tolerances.  What ``armcal predict
    --nominal`` and ``armcal measure`` before any calibration carry to the tip."""
    return np.diag(tolerance_vector(station) ** 2)


def reading_uncertainty_m(arm: ArmModel, counts, covariance15=None,
                          station: StationConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The honest 1-sigma (k = 1) uncertainty per axis of one measured tip.

    Returns ``(calibration_m, quantisation_m)``, each (3,): the parameter
    covariance ``covariance15`` (deg and m, 15x15) carried to the tip at
    ``counts``, and the reading's own quantisation (a count's uniform error
    through the joint Jacobian).  They add in quadrature.  ``covariance15``
    None means the arm is the nominal one and its covariance the prior,
    :func:`prior_covariance` of ``station`` (the ± then covers the nominal
    arm's real error).  What ``armcal measure`` and the capture session's
    toolbar both show.
    """
    if covariance15 is None:
        if station is None:
            raise ValueError("the prior covariance needs the station")
        covariance15 = prior_covariance(station)
    c = np.asarray(counts, dtype=float).reshape(3)
    cal = arm.tip_uncertainty_m(c, np.asarray(covariance15, dtype=float), quantisation=False)
    return cal, arm.tip_uncertainty_m(c, None, quantisation=True)


def tip_uncertainty_radius_mm(calibration_m: np.ndarray, quantisation_m: np.ndarray) -> float:
    """One figure for a tip's ± (mm, k = 1): the 1-sigma radius, root-sum-square
    of the three axes' total standard uncertainties."""
    return float(np.sqrt(np.sum(np.asarray(calibration_m) ** 2 + np.asarray(quantisation_m) ** 2)) * 1e3)
