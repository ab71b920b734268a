"""The errors a real arm has that the kinematic model lacks, found in a fit's residuals.

Three targeted tests, each linear like the session checks of
:mod:`calibrate.gof`: the fit's Jacobian (prior rows included) is projected
out of the regressors of the suspected error, so the χ² gain is what
refitting with that error free would gain, and under the model it is a χ²
with as many degrees of freedom as the error has terms:

* **an encoder's harmonic error** (``encoder_error``): per joint and
  harmonic (first, second), the joint's angle read with ``a sin(h phi) +
  b cos(h phi)`` deg added (``phi`` the encoder's own angle), 2 terms; the
  estimate as amplitude and phase, the parametrisation of
  :class:`calibrate.simulate.EncoderHarmonics`;
* **the plate moved** (``plate_moved``): the holes of a session, or of a
  session and every later one (a re-clamp starts a new setup), displaced by
  (x, y, z) and turned about the plate's normal through its centre, 4 terms;
* **the probe changed** (``probe_changed``): the tip moved along the last
  link from one pose on, within a session or between two, 1 term; every
  cut in capture order is tried (cumulative sums: no pass a cut).

A test scans several alternatives (joints and harmonics, sessions, cuts),
so its probability is Bonferroni's: the χ² tail of its best gain times the
number tried.  A finding is *significant* when that is below
:data:`P_FINDING` and its estimate is at least the size that matters
(:data:`MIN_ENCODER_AMPLITUDE_DEG`, :data:`MIN_PLATE_SHIFT_MM`,
:data:`MIN_PLATE_ROTATION_DEG`, :data:`MIN_PROBE_CHANGE_MM`).  Pure numpy
and scipy.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import chdtrc

from calibrate.setups import placement_columns_mm

#: a finding is significant when its Bonferroni probability under the model is below this
P_FINDING = 1e-3
#: ... and its estimate is at least this large: an encoder harmonic of a third of a count
MIN_ENCODER_AMPLITUDE_DEG = 0.12
#: ... a plate shifted this far (mm) or turned this much (deg) between setups
MIN_PLATE_SHIFT_MM = 0.3
MIN_PLATE_ROTATION_DEG = 0.05
#: ... a probe this much longer or shorter (mm)
MIN_PROBE_CHANGE_MM = 0.3
#: fewest poses on either side of a cut, and in a session tested for a plate setup
MIN_SEGMENT_POSES = 3
HARMONICS = (1, 2)

SYSTEMATIC_CAUSES = ("encoder_error", "plate_moved", "probe_changed")


@dataclass(frozen=True)
class Finding:
    """The best alternative of one targeted test, its χ² gain, probability and estimate in words."""

    cause: str  # one of SYSTEMATIC_CAUSES
    where: str  # "joint 2, first harmonic", "session 3 on", "pose 41 on"
    estimate: tuple[float, ...]  # encoder: (amplitude_deg, phase_deg); plate: (dx, dy, dz mm, rotation deg);
    #                              probe: (change_mm,)
    chi2_gain: float
    terms: int
    tests: int  # alternatives scanned
    p_value: float  # Bonferroni: tests x the χ² tail of the gain
    large_enough: bool
    words: str
    first_pose: int | None = None  # probe: index of the first pose after the change
    left_mm: float | None = None  # encoder: the largest tip error at the poses the fit cannot absorb (mm)

    @property
    def significant(self) -> bool:
        return bool(self.p_value < P_FINDING and self.large_enough)

    def to_dict(self) -> dict:
        return {"cause": self.cause, "where": self.where, "estimate": list(self.estimate),
                "chi2_gain": self.chi2_gain, "terms": self.terms, "tests": self.tests, "p_value": self.p_value,
                "significant": self.significant, "words": self.words, "first_pose": self.first_pose}


@dataclass(frozen=True)
class Residuals:
    """A fit's residuals and what the tests need of each pose (N poses, R rows, k parameters).

    ``q`` is an orthonormal basis (R, k) of the objective's Jacobian (whitened data rows, then
    prior rows), ``r`` its residuals (R,) at the fit, ``weights`` the whitening matrices (N, 3, 3)
    (1/mm), ``joint_dir_mm`` d tip / d theta (N, 3 axes, 3 joints) in mm per deg at the fit,
    ``encoder_deg`` each encoder's own angle (N, 3), ``signs`` the encoders' signs, ``probe_dir``
    d tip / d probe length (N, 3) mm per mm, ``targets_mm`` (N, 3), ``plate_centre_mm`` (x, y),
    ``sessions`` each pose's session and ``pose_ids`` its id (for the words), in capture order.
    """

    q: np.ndarray
    r: np.ndarray
    weights: np.ndarray
    joint_dir_mm: np.ndarray
    encoder_deg: np.ndarray
    signs: tuple[int, int, int]
    probe_dir: np.ndarray
    targets_mm: np.ndarray
    plate_centre_mm: tuple[float, float]
    sessions: Sequence[int | None]
    pose_ids: Sequence[int | None]

    @property
    def n(self) -> int:
        return len(self.weights)

    def whitened(self, d: np.ndarray) -> np.ndarray:
        """Regressor columns (R, m) of pose-space displacements ``d`` (N, 3, m) of the real tip
        against the model's: rows ``-W_n d_n`` (r = W (target - tip)), zero on the prior rows."""
        w = -np.einsum("nij,njm->nim", self.weights, d).reshape(3 * self.n, -1)
        return np.vstack([w, np.zeros((len(self.r) - w.shape[0], w.shape[1]))])


def _fit_columns(res: Residuals, cols: np.ndarray) -> tuple[np.ndarray, float, int]:
    """(coefficients, χ² gain, rank) of adding the regressor columns ``cols`` (R, m) to the fit."""
    perp = cols - res.q @ (res.q.T @ cols)
    scale = np.linalg.norm(cols, axis=0)
    keep = np.linalg.norm(perp, axis=0) > 1e-6 * np.where(scale > 0, scale, 1.0)
    coef = np.zeros(cols.shape[1])
    if not keep.any():
        return coef, 0.0, 0
    sol, _, rank, _ = np.linalg.lstsq(perp[:, keep], res.r, rcond=1e-9)
    coef[keep] = sol
    fitted = perp[:, keep] @ sol
    return coef, float(fitted @ fitted), int(rank)


def _bonferroni(gain: float, terms: int, tests: int) -> float:
    return float(min(1.0, tests * chdtrc(max(terms, 1), gain))) if tests else 1.0


def encoder_finding(res: Residuals) -> Finding | None:
    """The joint and harmonic whose error best explains the residuals (amplitude and phase)."""
    best: tuple[float, int, int, np.ndarray, np.ndarray] | None = None
    tests = 0
    for j in range(3):
        phi = np.deg2rad(res.encoder_deg[:, j])
        along = res.joint_dir_mm[:, :, j] * res.signs[j]  # the tip per degree of this encoder's reading
        for h in HARMONICS:
            d = np.stack([along * np.sin(h * phi)[:, None], along * np.cos(h * phi)[:, None]], axis=-1)
            # the model reads the angle with the error: its tip is off by +J sign e, so r = -W J sign e
            coef, gain, rank = _fit_columns(res, res.whitened(d))
            if rank == 0:
                continue
            tests += 1
            if best is None or gain > best[0]:
                best = (gain, j, h, coef, d)
    if best is None:
        return None
    gain, j, h, (a, b), d = best
    left_mm = _left_by_the_fit_mm(res, res.whitened(d) @ np.array([a, b]))
    amp, phase = float(np.hypot(a, b)), float(np.rad2deg(np.arctan2(b, a)) % 360.0)
    name = "first" if h == 1 else "second"
    words = (f"joint {j + 1}'s encoder reads with a {name}-harmonic error of {amp:.2f}° "
             f"(phase {phase:.0f}°): {amp / (360 / 1024):.1f} counts")
    return Finding("encoder_error", f"joint {j + 1}, {name} harmonic", (amp, phase), gain, 2, tests,
                   _bonferroni(gain, 2, tests), amp >= MIN_ENCODER_AMPLITUDE_DEG, words, left_mm=left_mm)


def _left_by_the_fit_mm(res: Residuals, col: np.ndarray) -> float:
    """The largest tip error (mm) at the poses of a whitened displacement ``col`` (R,) once the
    fit has absorbed what its parameters can (its part in the fit's basis taken out)."""
    perp = (col - res.q @ (res.q.T @ col))[: 3 * res.n].reshape(res.n, 3)
    tip = np.linalg.solve(res.weights, perp[:, :, None])[:, :, 0]
    return float(np.max(np.linalg.norm(tip, axis=1)))


def _session_order(sessions: Sequence[int | None]) -> tuple[list, np.ndarray]:
    keys = sorted({s for s in sessions if s is not None})
    index = np.array([-1 if s is None else keys.index(s) for s in sessions])
    return keys, index


@dataclass(frozen=True)
class _Gram:
    """The pieces of a regressor block's projected fit, summed over poses: ``B^T B``, ``Q^T B``
    and ``B^T r`` (``B`` the whitened columns on those poses' rows, ``Q`` the fit's basis)."""

    btb: np.ndarray
    qtb: np.ndarray
    btr: np.ndarray

    def __add__(self, other: _Gram) -> _Gram:
        return _Gram(self.btb + other.btb, self.qtb + other.qtb, self.btr + other.btr)

    def solve(self, qtr: np.ndarray) -> tuple[np.ndarray, float, int]:
        """(coefficients, χ² gain, rank) of the block projected out of the fit's columns."""
        m = self.btb - self.qtb.T @ self.qtb
        b = self.btr - self.qtb.T @ qtr
        vals, vecs = np.linalg.eigh(0.5 * (m + m.T))
        keep = vals > 1e-10 * max(float(np.max(np.diag(self.btb))), 1e-300)
        if not keep.any():
            return np.zeros(len(b)), 0.0, 0
        proj = vecs[:, keep].T @ b
        coef = vecs[:, keep] @ (proj / vals[keep])
        return coef, float(proj @ (proj / vals[keep])), int(keep.sum())


def _block_gram(res: Residuals, rows: np.ndarray, d: np.ndarray) -> _Gram:
    """The :class:`_Gram` of displacements ``d`` (n, 3, m) of the poses ``rows`` (indices)."""
    b = -np.einsum("nij,njm->nim", res.weights[rows], d).reshape(3 * len(rows), -1)
    data_rows = (3 * rows[:, None] + np.arange(3)).ravel()
    return _Gram(b.T @ b, res.q[data_rows].T @ b, b.T @ res.r[data_rows])


def plate_finding(res: Residuals) -> Finding | None:
    """The session (alone, or with every later one) whose holes best fit a moved plate.

    Each session's pieces are summed once, and "from session k on" from the last session back, so
    the test costs one pass over the poses however many sessions there are."""
    keys, index = _session_order(res.sessions)
    if len(keys) < 2:
        return None
    d_all = placement_columns_mm(res.targets_mm, res.plate_centre_mm)  # (N, 3, 4): x, y, z mm, turn deg
    qtr = res.q.T @ res.r
    rows_of = [np.flatnonzero(index == k) for k in range(len(keys))]
    alone = [_block_gram(res, rows, d_all[rows]) for rows in rows_of]
    sizes = [len(rows) for rows in rows_of]
    best: tuple[float, str, np.ndarray] | None = None
    tests = 0
    later, later_n = None, 0
    for k in range(len(keys) - 1, -1, -1):
        later = alone[k] if later is None else later + alone[k]
        later_n += sizes[k]
        candidates = [(alone[k], sizes[k], f"session {keys[k]}")]
        if 0 < k < len(keys) - 1:  # from the first session on is every pose; the last on is it alone
            candidates.append((later, later_n, f"session {keys[k]} on"))
        for gram, n_rows, where in candidates:
            if n_rows < MIN_SEGMENT_POSES or n_rows == res.n:
                continue
            coef, gain, rank = gram.solve(qtr)
            if rank == 0:
                continue
            tests += 1
            if best is None or gain > best[0]:
                best = (gain, where, coef)
    if best is None:
        return None
    gain, where, (dx, dy, dz, rot) = best
    shift = float(np.hypot(dx, dy))
    session = where.removesuffix(" on")
    turn = f"{abs(rot):.1f}" if abs(rot) >= 0.1 else f"{abs(rot):.2f}"
    moved = f"about {shift:.1f} mm in {_plane_axes(dx, dy)} and {turn}° about its normal"
    whose = (f"the plate moved {moved} since {session} (re-clamped?): the holes of it and every later session"
             if where.endswith(" on") else f"the plate sat {moved} elsewhere for {session} alone (re-clamped?): "
                                           "its holes")
    words = (f"{whose} fit a plate shifted {shift:.2f} mm in its plane (x {dx:+.2f} mm, y {dy:+.2f} mm), "
             f"{dz:+.2f} mm in height and turned {rot:+.3f}° about its normal")
    large = max(shift, abs(dz)) >= MIN_PLATE_SHIFT_MM or abs(rot) >= MIN_PLATE_ROTATION_DEG
    return Finding("plate_moved", where, (float(dx), float(dy), float(dz), float(rot)), gain, 4, tests,
                   _bonferroni(gain, 4, tests), bool(large), words)


def _plane_axes(dx_mm: float, dy_mm: float) -> str:
    """The plate's axis a shift is mostly along (``"x"``, ``"y"``), or ``"x and y"``."""
    if abs(dx_mm) >= 2.0 * abs(dy_mm):
        return "x"
    return "y" if abs(dy_mm) >= 2.0 * abs(dx_mm) else "x and y"


def probe_finding(res: Residuals) -> Finding | None:
    """The pose from which on the probe is best explained longer or shorter (one change point)."""
    n, m = res.n, MIN_SEGMENT_POSES
    if n < 2 * m:
        return None
    # a probe longer by v puts the real tip (the target) at +probe_dir v from the model's: r = +W probe_dir v
    u = -res.whitened(res.probe_dir[:, :, None])[:, 0]  # (R,): each pose's 3 rows
    u3, r3, q3 = u[: 3 * n].reshape(n, 3), res.r[: 3 * n].reshape(n, 3), res.q[: 3 * n].reshape(n, 3, -1)
    # the regressor of "longer from pose j on" is the sum of the poses' blocks from j: cumulative sums
    # from the end give every cut's |w|^2, w . r and Q^T w at once
    rev = slice(None, None, -1)
    w2 = np.cumsum(np.sum(u3 * u3, axis=1)[rev])[rev]
    wr = np.cumsum(np.sum(u3 * r3, axis=1)[rev])[rev]
    qw = np.cumsum(np.einsum("ni,nik->nk", u3, q3)[rev], axis=0)[rev]
    qr = res.q.T @ res.r
    cuts = np.arange(m, n - m + 1)
    perp2 = w2[cuts] - np.sum(qw[cuts] ** 2, axis=1)
    perp_r = wr[cuts] - qw[cuts] @ qr
    ok = perp2 > 1e-9 * np.maximum(w2[cuts], 1e-300)
    if not ok.any():
        return None
    gains = np.where(ok, perp_r**2 / np.where(ok, perp2, 1.0), 0.0)
    i = int(np.argmax(gains))
    cut, gain = int(cuts[i]), float(gains[i])
    change_mm = float(perp_r[i] / perp2[i])
    pid = res.pose_ids[cut]
    first = f"pose {pid}" if pid is not None else f"the {cut + 1}th pose"
    session = res.sessions[cut]
    within = ("" if session is None or cut == 0 or res.sessions[cut - 1] != session
              else f", within session {session}")
    words = (f"the probe changed (or was knocked) before {first}{within}: the poses from it on fit a tip "
             f"{abs(change_mm):.2f} mm {'longer' if change_mm > 0 else 'shorter'}")
    return Finding("probe_changed", f"{first} on", (change_mm,), gain, 1, int(ok.sum()),
                   _bonferroni(gain, 1, int(ok.sum())), abs(change_mm) >= MIN_PROBE_CHANGE_MM, words, first_pose=cut)


def systematic_findings(res: Residuals, encoder: bool = True) -> tuple[Finding, ...]:
    """The best alternative of each test (encoder, plate, probe), significant or not.

    ``encoder=False`` leaves the encoder test out: a fit that holds an encoder zero at nominal
    leaves its offset in the residuals, and over a joint's range a constant looks like a first
    harmonic (the fit's cause is then the held parameters, ``model``)."""
    found = (encoder_finding(res) if encoder else None, plate_finding(res), probe_finding(res))
    return tuple(f for f in found if f is not None)
