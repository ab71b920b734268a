"""A simulated arm: manufacturing errors, capture plans and encoder readings.

Used by the tests, the benchmark and the simulated board: perturb the nominal
arm the way manufacturing does, plan a well-spread capture session on the
plate, and produce the counts the 10-bit encoders of that (true) arm would
read with the tip in each hole.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibrate.errors import InputError
from calibrate.ik import ELBOWS, elbow_of, inverse_kinematics_deg, refine_batch_deg
from calibrate.kinematics import angles_to_counts
from calibrate.params import ALPHA, ZERO, A, D, nominal_vector
from calibrate.station import StationConfig, all_holes, plate_centre_xy_m, plate_hole
from calibrate.volume import working_volume

PlanEntry = tuple[str, float, str]  # (hole label, height_mm, elbow)


@dataclass(frozen=True)
class EncoderHarmonics:
    """An encoder's systematic angle error (its integral non-linearity) as harmonics of its own angle.

    Joint ``i``'s encoder reads its shaft at ``phi`` (deg, from the encoder's
    own zero) as ``phi + sum_k amplitude_deg[i][k] * sin((k + 1) * phi +
    phase_deg[i][k])``: ``k = 0`` the first harmonic (an eccentric magnet or
    code disc), ``k = 1`` the second (a tilted one).  The AS5040's datasheet
    allows up to 0.5 deg of such error.  The same parametrisation (amplitude
    and phase per harmonic per joint) as the simulated board's.
    """

    amplitude_deg: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] = (
        (0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
    phase_deg: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] = (
        (0.0, 0.0), (0.0, 0.0), (0.0, 0.0))

    def error_deg(self, phi_deg: np.ndarray) -> np.ndarray:
        """The reading's error (deg) at encoder angles ``phi_deg`` (N, 3)."""
        phi = np.deg2rad(np.asarray(phi_deg, float))
        amp, phase = np.asarray(self.amplitude_deg, float), np.deg2rad(np.asarray(self.phase_deg, float))
        k = np.arange(1, amp.shape[1] + 1)
        return np.sum(amp * np.sin(k * phi[..., None] + phase), axis=-1)

    @classmethod
    def one_joint(cls, joint: int, amplitude_deg: float, phase_deg: float, harmonic: int = 1) -> EncoderHarmonics:
        """One harmonic on one joint (1..3), the others exact."""
        amp = [[0.0, 0.0] for _ in range(3)]
        ph = [[0.0, 0.0] for _ in range(3)]
        amp[joint - 1][harmonic - 1], ph[joint - 1][harmonic - 1] = amplitude_deg, phase_deg
        return cls(_pairs(amp), _pairs(ph))


def _pairs(rows: list[list[float]]) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
    a, b, c = ((float(r[0]), float(r[1])) for r in rows)
    return a, b, c


@dataclass(frozen=True)
class PlateSetup:
    """Where the plate really is against where its tags say: a re-clamped plate.

    A hole tagged at ``p`` (frame 0) is really at ``Rz(rotation_deg) (p -
    c) + c + (dx_mm, dy_mm, dz_mm)``, ``c`` the plate's centre at the hole's
    height: the plate turned about its normal and shifted.
    """

    dx_mm: float = 0.0
    dy_mm: float = 0.0
    dz_mm: float = 0.0
    rotation_deg: float = 0.0

    def moved_m(self, targets_m: np.ndarray, centre_xy_m: tuple[float, float]) -> np.ndarray:
        """The real positions (N, 3) m of holes tagged at ``targets_m``."""
        t = np.asarray(targets_m, float).reshape(-1, 3)
        c, s = np.cos(np.deg2rad(self.rotation_deg)), np.sin(np.deg2rad(self.rotation_deg))
        x, y = t[:, 0] - centre_xy_m[0], t[:, 1] - centre_xy_m[1]
        out = np.column_stack([c * x - s * y + centre_xy_m[0], s * x + c * y + centre_xy_m[1], t[:, 2]])
        return out + np.array([self.dx_mm, self.dy_mm, self.dz_mm]) * 1e-3


def _uniform_magnitude(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    """Values with |v| uniform in [lo, hi] and a random sign."""
    return rng.uniform(lo, hi, n) * rng.choice([-1.0, 1.0], n)


def perturbed_arm(
    station: StationConfig,
    rng: np.random.Generator,
    length_error_m: tuple[float, float] = (0.5e-3, 2e-3),
    twist_error_deg: tuple[float, float] = (0.2, 1.0),
    zero_error_deg: tuple[float, float] = (0.1, 0.9),
    perturb_de: bool = False,
) -> np.ndarray:
    """A realistic "true" arm: the nominal one with manufacturing errors.

    Parameters
    ----------
    station : StationConfig
        Supplies the nominal parameters.
    rng : numpy.random.Generator
        Source of randomness.
    length_error_m : (float, float)
        Range of |error| of each length a0..a3, d1..d3 (m), random sign.
    twist_error_deg : (float, float)
        Range of |error| of each twist alpha0..alpha2 (deg), random sign.
    zero_error_deg : (float, float)
        Range of |error| of each encoder zero (deg), random sign.
    perturb_de : bool
        Also perturb ``de`` and ``alpha3`` (the tip offset along the last
        axis and its twist).  Off by default: the probe tip is on the last
        link's axis by construction.

    Returns
    -------
    ndarray, shape (15,)
        The true parameters (deg and m, ``PARAM_NAMES`` order).
    """
    p = nominal_vector(station).copy()
    n_twist = 4 if perturb_de else 3
    p[ALPHA][:n_twist] += _uniform_magnitude(rng, n_twist, *twist_error_deg)
    p[A] += _uniform_magnitude(rng, 4, *length_error_m)
    n_d = 4 if perturb_de else 3
    p[D][:n_d] += _uniform_magnitude(rng, n_d, *length_error_m)
    p[ZERO] += _uniform_magnitude(rng, 3, *zero_error_deg)
    return p


def capture_plan(station: StationConfig, n: int, rng: np.random.Generator) -> list[PlanEntry]:
    """A well-spread capture plan of ``n`` poses.

    Heights cycle through every plate height; each full cycle of heights
    is taken with the elbow up, the next with it down, and so on; holes are drawn without replacement from the
    whole plate (corners and centre alike).

    Returns
    -------
    list of (hole_label, height_mm, elbow)
    """
    if n < 0:
        raise ValueError("n must be >= 0")
    heights = list(station.plate.heights_mm)
    labels = [h.label for h in all_holes(station.plate, heights[0])]
    plan: list[PlanEntry] = []
    order = rng.permutation(len(labels))
    k = 0
    for i in range(n):
        if k == len(order):
            order, k = rng.permutation(len(labels)), 0
        height = heights[i % len(heights)]
        elbow = ELBOWS[(i // len(heights)) % 2]
        plan.append((labels[order[k]], float(height), elbow))
        k += 1
    return plan


def simulate_poses(
    true_params: np.ndarray,
    station: StationConfig,
    plan: list[PlanEntry],
    rng: np.random.Generator,
    jitter_counts: float = 0.0,
    encoder_error: EncoderHarmonics | None = None,
    plate_setup: PlateSetup | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The encoder counts the true arm reads with its tip in each planned hole.

    Parameters
    ----------
    true_params : ndarray, shape (15,)
        The true arm (its encoder zeros are the true mounting zeros).
    station : StationConfig
        Plate geometry, joint limits and the encoder signs and resolution.
    plan : list of (hole_label, height_mm, elbow)
        As from :func:`capture_plan`.
    rng : numpy.random.Generator
        Used for the jitter.
    jitter_counts : float
        Standard deviation (in counts) of Gaussian noise added to each joint
        angle before the encoder truncates it (the operator's seating of the
        tip, backlash).  0 gives pure 10-bit quantisation.

    Returns
    -------
    counts : ndarray of int, shape (N, 3)
        Truncated encoder counts, 0..counts_per_turn-1.
    targets_m : ndarray, shape (N, 3)
        The hole centres in frame 0, metres.
    """
    p = np.asarray(true_params, dtype=float)
    enc = station.encoders
    step_deg = 360.0 / enc.counts_per_turn
    angles = np.empty((len(plan), 3))
    targets = np.empty((len(plan), 3))
    grid = working_volume(station)
    index = {(lab, h, e): i for i, (lab, h, e) in enumerate(zip(grid.labels, grid.heights_mm.tolist(), grid.elbows))}
    seeds = np.full((len(plan), 3), np.nan)
    for k, (label, height_mm, elbow) in enumerate(plan):
        hole = plate_hole(station.plate, label, height_mm)
        targets[k] = hole.position_m
        i = index.get((hole.label, float(height_mm), elbow))
        if i is not None:
            seeds[k] = grid.angles_deg[i]
    tagged = targets.copy()
    if plate_setup is not None:
        targets = plate_setup.moved_m(targets, plate_centre_xy_m(station.plate))
    # plan entries on the nominal arm's working volume: Newton from the nominal
    # solution, all at once; anything else (or anything that fails) one by one
    fast = np.flatnonzero(np.all(np.isfinite(seeds), axis=1))
    if len(fast):
        a, err = refine_batch_deg(p, targets[fast], seeds[fast])
        angles[fast] = a
        limits = np.array(station.arm.joint_limits_deg)
        ok = (err < 1e-9) & np.all((a >= limits[:, 0]) & (a <= limits[:, 1]), axis=1)
        ok &= np.array([elbow_of(a[j]) == plan[k][2] for j, k in enumerate(fast)], dtype=bool)
        seeds[fast[~ok]] = np.nan
    for k in np.flatnonzero(~np.all(np.isfinite(seeds), axis=1)).tolist():
        label, height_mm, elbow = plan[k]
        try:
            angles[k] = inverse_kinematics_deg(p, targets[k], elbow, station)
        except InputError as err:
            hole = plate_hole(station.plate, label, height_mm)
            raise InputError(f"plan entry {k + 1} ({hole.label} at {height_mm:g} mm, elbow {elbow}): {err}") from err
    if jitter_counts > 0:
        angles = angles + rng.normal(0.0, jitter_counts * step_deg, angles.shape)
    if encoder_error is not None:  # each encoder reads its own angle with its error
        signs = np.asarray(enc.signs, float)
        phi = (angles - p[ZERO]) * signs
        angles = angles + signs * encoder_error.error_deg(phi)
    counts = angles_to_counts(angles, p[ZERO], enc.signs, enc.counts_per_turn)
    return counts.reshape(-1, 3), tagged


def simulate_bar_seatings(
    true_params: np.ndarray,
    station: StationConfig,
    length_mm: float,
    seatings: list[tuple[str, str, str]],
    rng: np.random.Generator,
    jitter_counts: float = 0.0,
) -> np.ndarray:
    """The counts the true arm reads with its tip in the ends of a bar placed in the volume.

    Parameters
    ----------
    length_mm : float
        The bar's true length (mm) at the test's temperature.
    seatings : list of (position, end, elbow)
        Each seating: a position of :data:`calibrate.artefact.POSITIONS` (``"P4"``), ``"A"`` or
        ``"B"`` and the elbow; a repeated entry is a repeated seating.
    jitter_counts : float
        As in :func:`simulate_poses`: each seating's own scatter before truncation.

    Returns
    -------
    ndarray of int, shape (N, 3)
    """
    from calibrate.artefact import ENDS, end_points_m, position

    p = np.asarray(true_params, dtype=float)
    enc = station.encoders
    angles = np.empty((len(seatings), 3))
    for k, (name, end, elbow) in enumerate(seatings):
        ends = end_points_m(station, position(name), length_mm)
        angles[k] = inverse_kinematics_deg(p, np.array(ends[ENDS.index(end)]), elbow, station)
    if jitter_counts > 0:
        angles = angles + rng.normal(0.0, jitter_counts * 360.0 / enc.counts_per_turn, angles.shape)
    return angles_to_counts(angles, p[ZERO], enc.signs, enc.counts_per_turn).reshape(-1, 3)
