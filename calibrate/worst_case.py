"""What a verification cannot see: the calibration's predicted errors over the whole working volume.

A verification measures a few dozen lengths; the arm then measures
everywhere.  From the calibration's parameter covariance ``C`` the model
knows where it is weak.  This module samples the calibration's error
``dp ~ N(0, C)`` (a fixed seed: the same figures for the same calibration)
and carries each sample to the tip at every location of a grid over the
working volume (:func:`volume_points`: holes spread over the plate, every
height, both elbows; linear, ``e = J dp``), adding each measured point's
own quantisation (its k = 2 share, ``2 sqrt(g (Q_a + Q_b) g)``) to each length error:

* :func:`predicted_length_error`: the worst length error ``|E|`` between any
  two points of the volume, and the worst ratio ``|E| / MPE_E(length)``, as
  a median and a 95 % upper bound over the samples (the k = 2 figure), with
  the probability that some length of the volume exceeds its MPE;
* :func:`worst_tip_error_bound_mm`: the 95 % bound of the calibration's
  worst tip error over the volume (a simultaneous bound: the largest of many
  correlated errors, not ``2 max sigma``);
* :func:`weak_locations`: the plate locations whose lengths the model
  predicts worst (where a verification should look).

Pure numpy.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from calibrate.arm import ArmModel, quantisation_sigma_deg
from calibrate.encoder_model import EncoderTerms, with_terms
from calibrate.jacobian import joint_space_jacobian
from calibrate.params import ZERO
from calibrate.station import StationConfig, plate_centre_xy_m, plate_hole
from calibrate.systematic import Finding
from calibrate.volume import working_volume

#: the coverage of the upper figures (k = 2 for a Gaussian; here a quantile of the samples)
COVERAGE = 0.95
N_SAMPLES = 400
#: samples of the worst tip error (:func:`worst_tip_error_bound_mm`): the 95 % quantile of 400
#: draws of a max has a relative standard error of about 3 %, and with a fixed seed that error
#: has the same sign for every calibration (the seed's 400 draws put the bound 1.7 % low in the
#: median over the fits of benchmarks/bench_coverage.py); 4000 draws bring the quantile's own
#: error under 1 %
TIP_SAMPLES = 4000
SEED = 20_261_221
_BLOCK = 512  # draws carried to the volume at a time: (M, 512) floats, a few megabytes


@dataclass(frozen=True)
class VolumePoints:
    """A grid of measured points over the working volume (a subset of :func:`working_volume`)."""

    index: np.ndarray  # into working_volume(station)
    labels: tuple[str, ...]
    heights_mm: np.ndarray
    elbows: tuple[str, ...]
    nominal_m: np.ndarray  # (M, 3) the holes' centres


def volume_points(station: StationConfig, column_step: int = 3, row_step: int = 4) -> VolumePoints:
    """Every ``column_step``-th column and ``row_step``-th row of the plate (the last ones and
    corners always), at every height, both elbows, where the nominal arm reaches."""
    grid = working_volume(station)
    plate = station.plate
    cols = sorted(set(range(0, len(plate.columns), column_step)) | {len(plate.columns) - 1})
    rows = sorted(set(range(0, plate.rows, row_step)) | {plate.rows - 1})
    keep_holes = {f"{plate.columns[c]}{r + 1}" for c in cols for r in rows}
    idx = np.array([i for i, lab in enumerate(grid.labels) if lab in keep_holes], dtype=int)
    from calibrate.station import plate_hole

    nominal = np.array([plate_hole(plate, grid.labels[i], grid.heights_mm[i]).position_m for i in idx])
    return VolumePoints(idx, tuple(grid.labels[i] for i in idx), grid.heights_mm[idx],
                        tuple(grid.elbows[i] for i in idx), nominal.reshape(-1, 3))


def _pairs(pts: VolumePoints) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i < j) of points at two different locations."""
    i, j = np.triu_indices(len(pts.labels), k=1)
    same = (np.array(pts.labels)[i] == np.array(pts.labels)[j]) & (pts.heights_mm[i] == pts.heights_mm[j])
    return i[~same], j[~same]


@dataclass(frozen=True)
class VolumeLengthError:
    """The predicted worst length error over the volume (mm) and its ratio to the MPE."""

    worst_e_mm: float  # median over the samples of max |E|
    worst_e_k2_mm: float  # the 95 % bound
    worst_ratio: float  # median of max |E| / MPE_E
    worst_ratio_k2: float  # its 95 % bound: above 1, some length of the volume likely exceeds its MPE
    p_exceed: float  # fraction of the samples where some length exceeds its MPE
    where: str  # the pair whose predicted error is widest
    n_points: int
    n_pairs: int
    worst_length_mm: float = float("nan")  # the length that is most often the worst ratio over the samples
    n_lengths_observed: int = 0  # measured lengths (a bar's positions) the prediction is conditioned on
    allowed_for: tuple[str, ...] = ()  # the encoder harmonics the calibration could not hold, allowed for

    @property
    def U_ratio(self) -> float:
        """The prediction's expanded uncertainty, as a fraction of the MPE: its 95 % bound less its median."""
        return max(self.worst_ratio_k2 - self.worst_ratio, 0.0)

    def to_dict(self) -> dict:
        return {"worst_e_mm": self.worst_e_mm, "worst_e_k2_mm": self.worst_e_k2_mm,
                "worst_ratio": self.worst_ratio, "worst_ratio_k2": self.worst_ratio_k2,
                "p_exceed": self.p_exceed, "where": self.where, "n_points": self.n_points,
                "n_pairs": self.n_pairs, "coverage": COVERAGE, "worst_length_mm": self.worst_length_mm,
                "U_ratio": self.U_ratio, "n_lengths_observed": self.n_lengths_observed,
                "allowed_for": list(self.allowed_for)}

    def describe(self) -> str:
        return (f"predicted worst E over the volume {self.worst_e_mm:.2f} mm (95 % bound {self.worst_e_k2_mm:.2f} mm, "
                f"{self.worst_ratio_k2:.2f} of the MPE; widest at {self.where}{self.allowance_words()})")

    def allowance_words(self) -> str:
        """``; allowing for the encoders' joint 1, first harmonic; ...`` (what the calibration's poses could
        not hold), or ''."""
        return "" if not self.allowed_for else ("; allowing for the encoders' " + "; ".join(self.allowed_for)
                                                 + ", which the calibration's poses could not hold")


def _point_jacobians(params15: np.ndarray, station: StationConfig, pts: VolumePoints) -> np.ndarray:
    """(M, 3, 15) d tip / d params at the points' joint angles (m per deg or m)."""
    angles = working_volume(station).angles_deg[pts.index]
    return joint_space_jacobian(np.asarray(params15, float), angles)


def _root(covariance15: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``R`` with ``C = R R^T`` (from C's eigenvectors; C positive semi-definite), and which of
    its columns are not zero (the directions C does not hold at zero)."""
    cov = np.asarray(covariance15, float)
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    return v * np.sqrt(np.clip(w, 0.0, None)), w > 0


def _samples(covariance15: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(15, n) samples of N(0, C) (C positive semi-definite)."""
    root, _ = _root(covariance15)
    return root @ rng.standard_normal((root.shape[0], n))


def length_quantisation_k2_mm(jac: np.ndarray, g: np.ndarray, i: np.ndarray, j: np.ndarray,
                              station: StationConfig) -> np.ndarray:
    """Expanded (k = 2) uncertainty (mm) of each length ``(i, j)`` from the two points' own
    quantisation: ``2 sqrt(g (Q_i + Q_j) g)``, ``Q = J_theta sigma_q^2 J_theta^T``."""
    jt = jac[:, :, ZERO]  # (M, 3, 3) m per deg
    sq = quantisation_sigma_deg(station.encoders.counts_per_turn)
    gi = np.einsum("pk,pkj->pj", g, jt[i])
    gj = np.einsum("pk,pkj->pj", g, jt[j])
    return 2.0 * sq * np.sqrt(np.sum(gi * gi, axis=1) + np.sum(gj * gj, axis=1)) * 1e3


@dataclass(frozen=True)
class LengthObserved:
    """Measured lengths (a calibrated bar's positions) as observations of the calibration's error:
    ``measured - calibrated = rows dp + noise``, one scalar each."""

    rows: np.ndarray  # (P, 15 + 2m) d measured length / d every fitted value (m per unit)
    error_m: np.ndarray  # (P,) measured - calibrated length (m)
    noise_m2: np.ndarray  # (P,) each length's own noise variance (quantisation, seating, the bar's U)


@dataclass(frozen=True)
class Observed:
    """Verification points as observations of the calibration's error: ``measured - nominal
    = J dp + noise`` at each point."""

    jacobian: np.ndarray  # (N, 3, 15 + 2m) d measured tip / d every fitted value (m per unit)
    residual_m: np.ndarray  # (N, 3) measured - nominal (m)
    noise_m2: np.ndarray  # (N, 3, 3) the points' own noise covariance (quantisation, the plate)
    lengths: LengthObserved | None = None  # measured lengths of a calibrated bar, beside the points


def _observation_rows(observed: Observed | None, n_params: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, y, R) of every observation: three a point, one a measured length."""
    hs, ys, rs = [], [], []
    lengths = None if observed is None else observed.lengths
    if observed is not None and len(observed.residual_m):
        n = len(observed.residual_m)
        hs.append(np.asarray(observed.jacobian, float).reshape(-1, n_params))
        ys.append(np.asarray(observed.residual_m, float).reshape(-1))
        r = np.zeros((3 * n, 3 * n))
        for k in range(n):
            r[3 * k:3 * k + 3, 3 * k:3 * k + 3] = observed.noise_m2[k]
        rs.append(r)
    if lengths is not None and len(lengths.error_m):
        hs.append(np.asarray(lengths.rows, float).reshape(-1, n_params))
        ys.append(np.asarray(lengths.error_m, float).reshape(-1))
        rs.append(np.diag(np.asarray(lengths.noise_m2, float).reshape(-1)))
    if not hs:
        return np.zeros((0, n_params)), np.zeros(0), np.zeros((0, 0))
    size = sum(len(y) for y in ys)
    r_all = np.zeros((size, size))
    at = 0
    for r in rs:
        r_all[at:at + len(r), at:at + len(r)] = r
        at += len(r)
    return np.vstack(hs), np.concatenate(ys), r_all


def conditioned(covariance15: np.ndarray, observed: Observed | None) -> tuple[np.ndarray, np.ndarray]:
    """(mean (15,), covariance (15, 15)) of the calibration's error ``dp = estimated - true`` given
    the verification points and measured lengths (a Gaussian update); without them ``(0, C)``."""
    cov = np.asarray(covariance15, float)
    h, y, r = _observation_rows(observed, cov.shape[0])
    if len(y) == 0:
        return np.zeros(cov.shape[0]), cov
    s = h @ cov @ h.T + r
    gain = np.linalg.solve(s, h @ cov).T  # C H^T S^-1
    post = cov - gain @ h @ cov
    return gain @ y, 0.5 * (post + post.T)


def predicted_length_error(arm: ArmModel, covariance15: np.ndarray, station: StationConfig, mpe,
                           *, quantisation: bool = True, n_samples: int = N_SAMPLES,
                           points: VolumePoints | None = None, observed: Observed | None = None) -> VolumeLengthError:
    """The calibration's predicted worst length error over the volume.

    Parameters
    ----------
    arm : calibrate.arm.ArmModel
        The calibration: its 15 parameters and its encoder terms (whose
        coefficients and covariance join the 15 parameters').
    covariance15 : ndarray
        The 15 parameters' covariance (deg and m).
    mpe : calibrate.verification.VerificationConfig
        ``MPE_E(length)``.
    quantisation : bool
        Add each length's expanded (k = 2) quantisation uncertainty to its
        calibration error: a length fails when ``|E_cal| + U_q > MPE_E``,
        its reading noise aside (:func:`length_quantisation_k2_mm`).
    observed : Observed, optional
        Verification points: the error is first conditioned on what they
        measured (:func:`conditioned`), so the figure is what the test and
        the model together say of the lengths the test did not measure (a bar's
        measured lengths too, ``observed.lengths``).
    """
    pts = volume_points(station) if points is None else points
    rng = np.random.default_rng(SEED)
    jac = _point_jacobians(arm.params, station, pts)
    jac, full = with_terms(arm.params, working_volume(station).angles_deg[pts.index], jac, covariance15, arm.encoder)
    i, j = _pairs(pts)
    d = pts.nominal_m[i] - pts.nominal_m[j]
    length_mm = np.linalg.norm(d, axis=1) * 1e3
    g = d / np.linalg.norm(d, axis=1)[:, None]
    rows = np.einsum("pk,pkq->pq", g, jac[i] - jac[j])  # (P, 15 + 2m) m per unit
    mean, cov = conditioned(full, observed)
    lengths = None if observed is None else observed.lengths
    e = np.abs(rows @ (mean[:, None] + _samples(cov, n_samples, rng))) * 1e3  # (P, S) mm
    sigma = np.sqrt(np.maximum(np.einsum("pq,qr,pr->p", rows, cov, rows), 0.0)) * 1e3
    if quantisation:
        e = e + length_quantisation_k2_mm(jac, g, i, j, station)[:, None]
    ratio = np.abs(e) / np.asarray(mpe.mpe_e_mm(length_mm), float)[:, None]
    worst_e = np.max(np.abs(e), axis=0)
    worst_ratio = np.max(ratio, axis=0)
    w = int(np.argmax(sigma))
    where = (f"{pts.labels[i[w]]} @ {pts.heights_mm[i[w]]:g} mm {pts.elbows[i[w]]} - "
             f"{pts.labels[j[w]]} @ {pts.heights_mm[j[w]]:g} mm {pts.elbows[j[w]]}")
    worst_pair = int(np.argmax(np.bincount(np.argmax(ratio, axis=0), minlength=len(i))))
    return VolumeLengthError(
        float(np.median(worst_e)), float(np.quantile(worst_e, COVERAGE)), float(np.median(worst_ratio)),
        float(np.quantile(worst_ratio, COVERAGE)), float(np.mean(worst_ratio > 1.0)), where,
        len(pts.labels), len(i), float(length_mm[worst_pair]),
        0 if lengths is None else len(lengths.error_m))


def worst_tip_error_bound_mm(params15: np.ndarray, covariance15: np.ndarray, station: StationConfig,
                             n_samples: int = TIP_SAMPLES, encoder: EncoderTerms | None = None) -> float:
    """The 95 % bound (the k = 2 max) of the calibration's worst tip error over the whole working
    volume (mm): the quantile of ``max_locations |J dp|`` over samples ``dp ~ N(0, C)``.

    :data:`TIP_SAMPLES` draws (a fixed seed: the same figure for the same
    calibration; the draws are made once a process, :func:`_tip_draws`), in blocks of
    :data:`_BLOCK` so that memory stays a few megabytes.  With ``C = R R^T`` (``R`` from C's
    eigenvectors) and ``dp = R z``, each location's ``J R`` is formed once, in mm, without the
    directions C leaves at zero (held parameters), and each of the tip's three axes is a product
    of its own, in single precision: the products are sums of a few dozen terms at most, so their
    rounding (about 1e-7 of the bound) is far below the quantile's own sampling error (about
    1 %); benchmarks/bench_worst_case.py prints both paths' bounds and their difference.
    ``encoder``'s terms (:class:`calibrate.encoder_model.EncoderTerms`) add their coefficients'
    columns and covariance."""
    grid = working_volume(station)
    jac = joint_space_jacobian(np.asarray(params15, float), grid.angles_deg)  # (M, 3, 15)
    jac, covariance15 = with_terms(params15, grid.angles_deg, jac, covariance15, encoder)
    m = jac.shape[0]
    root, keep = _root(covariance15)
    z = _tip_draws(root.shape[0], n_samples)[keep]  # _samples' draws
    axes = np.ascontiguousarray(((jac.reshape(3 * m, -1) @ root[:, keep]) * 1e3).reshape(m, 3, -1)
                                .transpose(1, 0, 2), dtype=np.float32)  # (3, M, k) mm per unit of z
    worst = np.empty(n_samples)
    for start in range(0, n_samples, _BLOCK):
        block = z[:, start:start + _BLOCK]
        sq = np.zeros((m, block.shape[1]), dtype=np.float32)
        for axis in axes:
            e = axis @ block
            sq += e * e
        worst[start:start + _BLOCK] = np.sqrt(np.max(sq, axis=0))
    return float(np.quantile(worst, COVERAGE))


@functools.lru_cache(maxsize=4)
def _tip_draws(n_params: int, n_samples: int) -> np.ndarray:
    """The fixed-seed draws ``z`` of :func:`worst_tip_error_bound_mm` (read-only, single precision)."""
    z = np.random.default_rng(SEED).standard_normal((n_params, n_samples)).astype(np.float32)
    z.flags.writeable = False
    return z


def observed_points(arm: ArmModel, counts: np.ndarray, nominal_m: np.ndarray,
                    station: StationConfig) -> Observed:
    """Verification points (counts and the holes' centres) as :class:`Observed` for the model ``arm``
    (its Jacobian with the encoder terms' columns, :meth:`calibrate.arm.ArmModel.model_jacobian`)."""
    c = np.asarray(counts, float).reshape(-1, 3)
    jac = arm.model_jacobian(c)
    noise = arm.quantisation_covariance_m2(jac=jac) + (station.plate.hole_tolerance_m ** 2 / 3.0
                                                      + station.calibration.tip_sigma_m ** 2) * np.eye(3)
    return Observed(jac, arm.tip_m(c) - np.asarray(nominal_m, float).reshape(-1, 3), noise)


def weak_locations(params15: np.ndarray, covariance15: np.ndarray, station: StationConfig,
                   n: int = 4) -> list[tuple[str, float]]:
    """The ``n`` plate locations (hole, height_mm) whose lengths the calibration predicts worst.

    Greedy over the pairs of :func:`volume_points`: the pair with the widest
    predicted length error (1 sigma, from the covariance) gives its two
    locations, then the next widest pair with a new location, until ``n``.
    """
    pts = volume_points(station)
    jac = _point_jacobians(params15, station, pts)
    i, j = _pairs(pts)
    d = pts.nominal_m[i] - pts.nominal_m[j]
    g = d / np.linalg.norm(d, axis=1)[:, None]
    rows = np.einsum("pk,pkq->pq", g, jac[i] - jac[j])
    sigma = np.sqrt(np.maximum(np.einsum("pq,qr,pr->p", rows, np.asarray(covariance15, float), rows), 0.0))
    chosen: list[tuple[str, float]] = []
    for p in np.argsort(-sigma, kind="stable"):
        for k in (i[p], j[p]):
            loc = (pts.labels[k], float(pts.heights_mm[k]))
            if loc not in chosen and len(chosen) < n:
                chosen.append(loc)
        if len(chosen) >= n:
            break
    return chosen


#: a targeted test's finding widens the volume's k = 2 bound by the tip error it leaves
#: unmodelled when its Bonferroni probability under the model is below this: ten times the
#: alarm's (docs/calibration.md, "the errors a real arm has", has the figures)
P_MODEL_ERROR = 0.01


def model_error_mm(findings: Sequence[Finding], station: StationConfig, p_limit: float = P_MODEL_ERROR) -> float:
    """The largest tip error over the working volume (mm) that the targeted tests' findings leave
    out of the model, summed over the tests whose probability is below ``p_limit``.

    A finding whose probability under the model is small is an error the fit carries unmodelled,
    of its estimate's size, whether or not it reaches its alarm (a significant one fails the fit,
    but its bound still says how far off it is): a probe change moves the tip by its length, a
    moved plate by its shift plus its turn times the volume's largest distance from the plate's
    centre, an encoder harmonic by the largest tip error it leaves at the poses once the fit has
    absorbed what the zeros and lengths can (``Finding.left_mm``; its amplitude times the joint's
    largest lever over the volume over-states that by up to ten times on ordinary sets)."""
    total = 0.0
    for f in findings:
        if f.p_value >= p_limit:
            continue
        if f.cause == "encoder_error" and f.left_mm is not None:
            total += f.left_mm
        elif f.cause == "probe_changed":
            total += abs(f.estimate[0])
        elif f.cause == "plate_moved":
            dx, dy, dz, rot = f.estimate
            total += float(np.sqrt(dx * dx + dy * dy + dz * dz)) + abs(np.deg2rad(rot)) * _plate_radius_mm(station)
    return total


def _plate_radius_mm(station: StationConfig) -> float:
    """The largest distance (mm) of a hole the volume reaches from the plate's centre."""
    grid = working_volume(station)
    cx, cy = plate_centre_xy_m(station.plate)
    xy = np.array([plate_hole(station.plate, label, 0.0).position_m[:2] for label in set(grid.labels)])
    return float(np.max(np.hypot(xy[:, 0] - cx, xy[:, 1] - cy))) * 1e3
