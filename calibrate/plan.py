"""Which poses to capture next: an I-optimal plan over the working volume.

Given the poses a station already holds and the model it would calibrate
from (the active calibration, or the nominal arm), :func:`plan_poses`
chooses the plate holes, heights and elbows that most lower the predicted
tip variance summed over the whole working volume (every reachable hole,
height and elbow: I-optimal; ``criterion="worst"`` lowers its largest,
G-optimal, and ``"d"`` raises ``log det`` of the information matrix,
D-optimal): greedily one at a time, then by exchange passes; and it
predicts the worst 1-sigma tip uncertainty over the volume once each is
taken.  :func:`design_bound_mm` is the least RMS uncertainty over the
volume that any N poses can give (the approximate design), the yardstick
of a plan.

The information matrix is the generalised least-squares one,
``M = P0 + sum_k J_k^T W_k J_k``, in the fit's scaled units (deg and mm):

* ``J_k`` (3 x 15): d tip / d parameters at pose k, mm per deg or mm;
* ``W_k`` (3 x 3): the inverse covariance of pose k's tip reading from
  encoder quantisation (a count reads as the centre of its bin: an error
  uniform over one count, standard deviation ``step / sqrt(12)``, carried
  to the tip by the joint Jacobian), plus a small seating floor;
* ``P0``: a weak prior (lengths :data:`PRIOR_LENGTH_MM`, angles
  :data:`PRIOR_ANGLE_DEG`), so that an empty station (no pose yet) has a
  finite starting uncertainty.

The predicted uncertainty of the tip at a pose p is
``u_p = sqrt(trace(J_p M^-1 J_p^T))`` (mm, the 1-sigma radius); the plan
reports the largest over every reachable hole, height and elbow.
Directions of parameter space no pose can see (combinations the fit cannot
identify) move no tip, so the prior on them does not show in ``u``.

Pure: numpy in, frozen dataclasses out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from calibrate.encoder_model import PRIOR_SIGMA_DEG, terms_jacobian
from calibrate.errors import InputError
from calibrate.jacobian import joint_space_jacobian
from calibrate.kinematics import counts_to_angles_deg, wrap_deg
from calibrate.params import IS_ANGLE, PARAM_NAMES, ZERO, tolerance_vector
from calibrate.readiness import MIN_POSES_TO_CALIBRATE
from calibrate.station import StationConfig
from calibrate.volume import reachable_locations

#: prior 1-sigma of a length (mm) and an angle (deg): ten times the manufacturing
#: spread, so that it keeps an empty station's uncertainty finite without steering
#: the choice (the lm fit itself has no prior; a tight one here undervalues the
#: poses that separate weakly determined parameters; see benchmarks/bench_plan.py)
PRIOR_LENGTH_MM = 20.0
PRIOR_ANGLE_DEG = 10.0
#: seating of the tip in a hole (mm, 1-sigma per axis), added to quantisation
SEATING_MM = 0.02
#: a pose "stops paying" when it (with the next LOOKAHEAD poses of the plan, for the
#: greedy choice gains unevenly) improves the worst uncertainty by less than this
STOP_GAIN_PCT = 3.0
LOOKAHEAD = 2
VOLUME_STRIDE = 1  # every volume pose (a coarser volume made the plans clearly worse)

CRITERIA = ("average", "worst", "d")
#: at most this many exchange passes after the greedy choice (they stop when a pass
#: changes nothing; 6 against 2 lowered the 12-pose plan's median error
#: over the volume by about 1 % and cost 0.2 s, benchmarks/bench_plan.py)
EXCHANGE_PASSES = 6

Tag = tuple[str, float, str]
_SCALE = np.where(IS_ANGLE, 1.0, 1000.0)  # deg/m -> deg/mm


@dataclass(frozen=True)
class PlannedPose:
    """One suggestion and what it buys."""

    hole: str
    height_mm: float
    elbow: str
    predicted_max_u_mm: float  # worst tip uncertainty over the volume once this pose is taken
    gain_pct: float  # % a pose improves the worst uncertainty (mean over it and the next LOOKAHEAD)

    @property
    def pays(self) -> bool:
        return self.gain_pct >= STOP_GAIN_PCT

    def tag(self) -> str:
        return f"{self.hole} {self.height_mm:g} {self.elbow}"


@dataclass(frozen=True)
class Plan:
    """The suggestions, and where the station stands."""

    poses: tuple[PlannedPose, ...]
    current_max_u_mm: float
    n_taken: int
    stops_paying_at: int | None  # index in ``poses`` of the first that gains < STOP_GAIN_PCT
    good_enough_at: int | None  # poses to take (0: none) until promotion is possible and poses stop paying

    @property
    def good_enough_now(self) -> bool:
        return self.good_enough_at == 0

    def advice(self) -> str:
        """One sentence for the operator."""
        if self.good_enough_now:
            return (f"good enough to promote: {self.n_taken} poses, worst predicted tip uncertainty "
                    f"{self.current_max_u_mm:.3f} mm, and a further pose improves it by under "
                    f"{STOP_GAIN_PCT:g} %")
        if self.stops_paying_at == 0 and self.n_taken < MIN_POSES_TO_CALIBRATE:
            return (f"further poses improve the worst uncertainty by under {STOP_GAIN_PCT:g} % each, but a "
                    f"calibration needs at least {MIN_POSES_TO_CALIBRATE} poses "
                    f"({MIN_POSES_TO_CALIBRATE - self.n_taken} more)")
        if self.good_enough_at is not None:
            return (f"good enough to promote after {self.good_enough_at} more pose(s) of this plan "
                    f"(worst predicted tip uncertainty then "
                    f"{self.poses[self.good_enough_at - 1].predicted_max_u_mm:.3f} mm)")
        return f"keep capturing: each of these poses improves the worst case by {STOP_GAIN_PCT:g} % or more"

    def to_dict(self) -> dict:
        return {
            "plan": [{"hole": p.hole, "height_mm": p.height_mm, "elbow": p.elbow,
                      "predicted_max_u_mm": round(p.predicted_max_u_mm, 4), "gain_pct": round(p.gain_pct, 2),
                      "pays": p.pays} for p in self.poses],
            "current_max_u_mm": round(self.current_max_u_mm, 4),
            "n_taken": self.n_taken,
            "stops_paying_at": self.stops_paying_at,
            "good_enough_at": self.good_enough_at,
            "advice": self.advice(),
        }


@dataclass(frozen=True)
class Candidates:
    """Every reachable (hole, height, elbow) of the plate, with its angles (deg)."""

    tags: tuple[Tag, ...]
    angles_deg: np.ndarray  # (K, 3)


def candidate_poses(station: StationConfig, params15: np.ndarray) -> Candidates:
    """Every plate hole at every height with each elbow that the arm ``params15`` reaches."""
    grid = reachable_locations(station, params15)
    if not grid.labels:
        raise InputError("no plate hole is reachable by the arm: check the station's plate and arm")
    tags = tuple((label, float(h), elbow) for label, h, elbow in zip(grid.labels, grid.heights_mm, grid.elbows))
    return Candidates(tags, grid.angles_deg)


def _pose_terms(params15: np.ndarray, angles_deg: np.ndarray, counts_per_turn: int):
    """Scaled Jacobians (K, 3, 15) mm per deg/mm and reading weights (K, 3, 3) of poses."""
    jac = joint_space_jacobian(params15, angles_deg) * 1000.0 / _SCALE  # mm per deg / mm
    step_deg = 360.0 / counts_per_turn
    jq = jac[:, :, ZERO]  # d tip / d theta (mm per deg)
    cov = np.einsum("kij,klj->kil", jq, jq) * (step_deg ** 2 / 12.0) + np.eye(3) * SEATING_MM ** 2
    return jac, np.linalg.inv(cov)


PRIORS = ("tolerances", "weak")


def _prior(station: StationConfig | None = None, prior: str = "weak") -> np.ndarray:
    """Prior information (scaled units): the station's tolerances (what the MAP
    fit uses) or the weak :data:`PRIOR_LENGTH_MM` / :data:`PRIOR_ANGLE_DEG` one."""
    if prior == "tolerances" and station is not None:
        sd = tolerance_vector(station) * _SCALE
    else:
        sd = np.where(IS_ANGLE, PRIOR_ANGLE_DEG, PRIOR_LENGTH_MM)
    return np.diag(1.0 / sd ** 2)


def _scores(criterion: str, cov: np.ndarray, a: np.ndarray, cjac: np.ndarray) -> np.ndarray:
    """Score of adding each candidate (higher is better) to a plan of covariance ``cov``."""
    s = np.einsum("kip,pq,kjq->kij", a, cov, a) + np.eye(3)  # I + A M^-1 A^T per candidate
    if criterion == "d":
        # log det(M + A^T A) - log det M = log det(I + A M^-1 A^T)
        return np.linalg.slogdet(s)[1]
    # Woodbury: the variance at volume pose e falls by tr(G S^-1 G^T), G = J_e M^-1 A^T
    if criterion == "average":
        # summed over the volume: tr(S^-1 A C Q C A^T), Q = sum_e J_e^T J_e, so one
        # 15x15 matrix stands for every volume pose (the variance before is the same
        # for every candidate, so the mean fall orders them as the mean after does)
        q = np.einsum("eip,eiq->pq", cjac, cjac)
        h = a @ (cov @ q @ cov)  # (K, 3, 15)
        return np.sum(np.linalg.inv(s) * np.einsum("kip,kjp->kij", h, a), axis=(1, 2)) / len(cjac)
    b = cjac @ cov  # (E, 3, 15)
    e, k = len(cjac), len(a)
    g = (b.reshape(e * 3, -1) @ a.reshape(k * 3, -1).T).reshape(e, 3, k, 3).transpose(0, 2, 1, 3)  # (E, K, 3, 3)
    drop = np.sum((g @ np.linalg.inv(s)[None]) * g, axis=(2, 3))
    var = np.einsum("kip,kip->k", b, cjac)
    after = var[:, None] - drop
    return -np.max(after, axis=0) if criterion == "worst" else -np.mean(after, axis=0)


def _max_u_mm(cov: np.ndarray, eval_jac: np.ndarray) -> float:
    var = np.einsum("kip,pq,kiq->k", eval_jac, cov, eval_jac)
    return float(np.sqrt(np.max(np.maximum(var, 0.0))))


def information(params15: np.ndarray, angles_deg: np.ndarray, counts_per_turn: int,
                prior0: np.ndarray | None = None) -> np.ndarray:
    """``P0 + sum J^T W J`` of poses at ``angles_deg`` (N, 3)."""
    m = _prior() if prior0 is None else prior0.copy()
    return m + pose_information(params15, angles_deg, counts_per_turn)


#: poses whose Jacobians are held at once by :func:`pose_information` (about 4 MB of them)
INFORMATION_CHUNK = 10_000


def pose_information(params15: np.ndarray, angles_deg: np.ndarray, counts_per_turn: int,
                     weights: np.ndarray | None = None) -> np.ndarray:
    """``sum_k w_k J_k^T W_k J_k`` of poses at ``angles_deg`` (N, 3), without a prior (15 x 15).

    ``weights`` (N,) counts how many poses read each row (default 1 each): a
    station's poses grouped by identical counts give the same sum as one row a
    pose.  The Jacobians are made :data:`INFORMATION_CHUNK` poses at a time, so
    a million readings need a few MB, not gigabytes.
    """
    angles = np.asarray(angles_deg, float).reshape(-1, 3)
    w_all = np.ones(len(angles)) if weights is None else np.asarray(weights, float).reshape(-1)
    if len(w_all) != len(angles):
        raise InputError(f"{len(w_all)} weights for {len(angles)} poses")
    total = np.zeros((len(_SCALE), len(_SCALE)))
    for start in range(0, len(angles), INFORMATION_CHUNK):
        jac, w = _pose_terms(params15, angles[start:start + INFORMATION_CHUNK], counts_per_turn)
        wj = np.matmul(w, jac) * w_all[start:start + INFORMATION_CHUNK, None, None]  # (k, 3, 15)
        total += jac.reshape(-1, total.shape[0]).T @ wj.reshape(-1, total.shape[0])  # one product, not a k-loop
    return total


@dataclass(frozen=True)
class TakenPoses:
    """What the poses a station holds give a plan: their summed information, how many, where.

    ``information`` is ``sum J^T W J`` of the poses (scaled units, no prior;
    :func:`pose_information`), ``n`` how many poses it sums and ``tags`` the
    (hole, height_mm, elbow) they were taken at (a planned pose never repeats one).
    """

    information: np.ndarray
    n: int
    tags: frozenset[Tag]

    @classmethod
    def of(cls, station: StationConfig, params15: np.ndarray, counts: np.ndarray,
           tags: Sequence[Tag] = (), weights: np.ndarray | None = None) -> TakenPoses:
        """The poses ``counts`` (N, 3), read ``weights`` times each (default once), at ``tags``."""
        p = np.asarray(params15, float)
        enc = station.encoders
        counts = np.asarray(counts, float).reshape(-1, 3)
        angles = counts_to_angles_deg(counts, p[ZERO], enc.signs, enc.counts_per_turn)
        n = len(counts) if weights is None else int(np.sum(weights))
        return cls(pose_information(p, angles, enc.counts_per_turn, weights), n, _tag_set(tags))


def _tag_set(tags: Sequence[Tag]) -> frozenset[Tag]:
    return frozenset((t[0], round(float(t[1]), 6), t[2]) for t in tags)


@dataclass(frozen=True)
class DesignTerms:
    """What a design's predicted uncertainty over the volume is made of (scaled units)."""

    pose_info: np.ndarray  # (K, 15, 15) J_k^T W_k J_k of each candidate
    volume_q: np.ndarray  # (15, 15) mean J_e^T J_e over the volume (the candidates)
    prior: np.ndarray  # (15, 15) the plan's prior information


def design_terms(station: StationConfig, params15: np.ndarray, candidates: Candidates,
                 prior: str = "weak") -> DesignTerms:
    """:class:`DesignTerms` of the candidates at the arm ``params15``."""
    jac, w = _pose_terms(np.asarray(params15, float), candidates.angles_deg, station.encoders.counts_per_turn)
    info = np.einsum("kip,kij,kjq->kpq", jac, w, jac)
    return DesignTerms(info, np.einsum("eip,eiq->pq", jac, jac) / len(jac), _prior(station, prior))


def volume_rms_mm(info: np.ndarray, volume_q: np.ndarray) -> float:
    """Predicted RMS tip uncertainty over the volume (mm) of information ``info``:
    ``sqrt(tr(Q M^-1))`` with ``Q`` the volume's mean ``J_e^T J_e``."""
    return float(np.sqrt(max(np.trace(volume_q @ np.linalg.inv(info)), 0.0)))


def design_bound_mm(pose_info: np.ndarray, volume_q: np.ndarray, prior: np.ndarray, n: int,
                    iterations: int = 2000) -> float:
    """The least predicted RMS tip uncertainty over the volume that any ``n``
    of the candidate poses can give: the approximate I-optimal design.

    Each candidate ``k`` adds the information ``pose_info[k]`` (p x p); a
    design of ``n`` poses has ``M = prior + n sum_k w_k pose_info[k]`` with
    weights ``w`` on the simplex, and the bound minimises ``tr(Q M^-1)``
    over them (the multiplicative algorithm with the square root that makes
    it monotonic for this criterion, ``w_k <- w_k sqrt(tr(I_k M^-1 Q M^-1))
    / sum``; without it the weights oscillate), allowing what no real plan
    can do, splitting a pose
    between candidates: a lower bound of every plan of ``n`` distinct
    poses, reached within a few percent by a good one.

    Returns
    -------
    float
        ``sqrt(min tr(Q M^-1))``, mm.
    """
    if n < 1:
        raise InputError(f"the bound needs at least 1 pose, not {n}")
    k = len(pose_info)
    w = np.full(k, 1.0 / k)
    for _ in range(iterations):
        mi = np.linalg.inv(prior + n * np.einsum("k,kpq->pq", w, pose_info))
        d = np.sqrt(np.maximum(np.einsum("kpq,qp->k", pose_info, mi @ volume_q @ mi), 0.0))
        w = w * d / (w @ d)
    return volume_rms_mm(prior + n * np.einsum("k,kpq->pq", w, pose_info), volume_q)


def plan_poses(
    station: StationConfig,
    params15: np.ndarray,
    taken_counts: np.ndarray,
    taken_tags: Sequence[Tag] = (),
    choice: PlanChoice | None = None,
) -> Plan:
    """The next poses (I-optimal by default) and their predicted worst uncertainty.

    Parameters
    ----------
    station : StationConfig
        Plate, joint limits, encoder mounting.
    params15 : ndarray, shape (15,)
        The model the station calibrates from (active calibration or nominal).
    taken_counts : array_like, shape (N, 3)
        Encoder counts of every non-excluded pose of the station (N may be 0).
    taken_tags : sequence of (hole, height_mm, elbow)
        Their tags: a planned pose never repeats one.
    choice : PlanChoice, optional
        How many poses, among which candidates, by which criterion, with how many exchange passes
        and which prior (:class:`PlanChoice`; default ``PlanChoice()``: 5 I-optimal poses).

    Returns
    -------
    Plan
    """
    taken = TakenPoses.of(station, params15, taken_counts, taken_tags)
    return plan_from_taken(station, params15, taken, choice)


@dataclass(frozen=True)
class PlanChoice:
    """How a plan is chosen: how many poses, among which candidates, by which criterion
    (:func:`plan_poses` after the poses taken).

    Attributes
    ----------
    n : int
        How many suggestions (at least 1).
    candidates : Candidates, optional
        Precomputed :func:`candidate_poses` for ``params15``.
    criterion : {"average", "worst", "d"}
        Each pose is the one that most lowers the mean tip variance over
        the working volume (``"average"``, I-optimal), its largest
        (``"worst"``), or that most raises ``log det M`` (``"d"``, D-optimal).
    exchange_passes : int
        After the greedy choice, at most this many passes of exchanging each
        planned pose for the best one given the others (0: greedy only).
    prior : {"weak", "tolerances"}
        The prior information of the parameters: the weak one of
        :data:`PRIOR_LENGTH_MM` / :data:`PRIOR_ANGLE_DEG` (the default), or the
        station's tolerances, which the MAP fit uses (in the benchmark they
        steer the choice towards poses the prior already pins, and plan worse).
    """

    n: int = 5
    candidates: Candidates | None = None
    criterion: str = "average"
    exchange_passes: int = EXCHANGE_PASSES
    prior: str = "weak"


def plan_from_taken(station: StationConfig, params15: np.ndarray, taken: TakenPoses,
                    choice: PlanChoice | None = None) -> Plan:
    """:func:`plan_poses` from what the poses taken give (:class:`TakenPoses`), not the poses:
    a station of a million poses plans from one 15 x 15 matrix and its tags."""
    choice = choice or PlanChoice()
    n, criterion, exchange_passes = choice.n, choice.criterion, choice.exchange_passes
    if n < 1:
        raise InputError(f"the plan needs at least 1 pose, not {n}")
    if criterion not in CRITERIA:
        raise InputError(f"unknown plan criterion {criterion!r} (choose one of {', '.join(CRITERIA)})")
    p = np.asarray(params15, float)
    enc = station.encoders
    cand = choice.candidates or candidate_poses(station, p)
    if choice.prior not in PRIORS:
        raise InputError(f"unknown plan prior {choice.prior!r} (choose one of {', '.join(PRIORS)})")
    m = _prior(station, choice.prior) + taken.information
    cjac, cw = _pose_terms(p, cand.angles_deg, enc.counts_per_turn)
    cw_half = np.linalg.cholesky(cw)  # W = L L^T
    a = np.einsum("kji,kjp->kip", cw_half, cjac)  # L^T J, (K, 3, 15): information J^T W J = A^T A
    used = taken.tags
    free = np.array([(t[0], round(t[1], 6), t[2]) not in used for t in cand.tags])
    cov = np.linalg.inv(m)
    current = _max_u_mm(cov, cjac)
    base = m.copy()

    volume = cjac[::VOLUME_STRIDE]  # the choice weighs every VOLUME_STRIDE-th volume pose (speed)

    def best(m_now: np.ndarray, allowed: np.ndarray) -> int:
        idx = np.flatnonzero(allowed)
        return int(idx[np.argmax(_scores(criterion, np.linalg.inv(m_now), a[idx], volume))])

    # greedy choice of the set, then exchange passes: each pose in turn is
    # replaced by the best candidate given the others (Fedorov's exchange)
    picked: list[int] = []
    for _ in range(min(n + LOOKAHEAD, int(free.sum()))):
        k = best(base + sum((a[j].T @ a[j] for j in picked), np.zeros_like(base)), free)
        picked.append(k)
        free[k] = False
    for _ in range(exchange_passes):
        changed = False
        for i in range(len(picked)):
            others = picked[:i] + picked[i + 1:]
            m_others = base + sum((a[j].T @ a[j] for j in others), np.zeros_like(base))
            allowed = free.copy()
            allowed[picked[i]] = True
            k = best(m_others, allowed)
            if k != picked[i]:
                free[picked[i]], free[k] = True, False
                picked[i] = k
                changed = True
        if not changed:
            break
    # the order to take them in: greedily, so that each prefix is a good plan too
    chosen: list[tuple[int, float]] = []
    m = base.copy()
    left = np.zeros(len(cand.tags), bool)
    left[picked] = True
    while left.any():
        k = best(m, left)
        left[k] = False
        m = m + a[k].T @ a[k]
        chosen.append((k, _max_u_mm(np.linalg.inv(m), cjac)))
    us = [current] + [u for _, u in chosen]
    out: list[PlannedPose] = []
    for i, (k, u) in enumerate(chosen[:n]):
        before = us[i]
        window = us[i + 1:i + 2 + LOOKAHEAD]  # this pose and the next LOOKAHEAD together
        per_pose = (before - min(window)) / before * 100.0 / len(window) if before > 0 else 0.0
        label, h, e = cand.tags[k]
        out.append(PlannedPose(label, h, e, u, per_pose))
    n_taken = taken.n
    stops = next((i for i, q in enumerate(out) if not q.pays), None)
    good = None
    if stops is not None:
        good = max(stops, MIN_POSES_TO_CALIBRATE - n_taken, 0)
        if good > len(out):
            good = None
    return Plan(tuple(out), current, n_taken, stops, good)


@dataclass(frozen=True)
class TermHold:
    """How well poses hold one encoder term (:mod:`calibrate.encoder_select`): each of its two
    coefficients' (cos, sin) data fraction ``1 - posterior / prior variance`` with the 15
    parameters (the station's tolerances as their prior, the fit's) and any plate placements free,
    and the parameter each coefficient is most correlated with (what absorbs it)."""

    term: tuple[int, int]
    data_fraction: tuple[float, float]
    absorbed_by: tuple[str, str]
    correlation: tuple[float, float]

    @property
    def held(self) -> float:
        """The smaller data fraction: what the selection rule compares with its threshold."""
        return min(self.data_fraction)


def whitened_columns(station: StationConfig, params15: np.ndarray, angles_deg: np.ndarray,
                     terms: Sequence[tuple[int, int]] = (), extra_columns_mm: np.ndarray | None = None) -> np.ndarray:
    """(N, 3, 15 + 2 m + e) the poses' Jacobian whitened by their readings' noise (a plan's weights,
    scaled units): the 15 parameters, then each encoder term's cos and sin coefficient (mm per deg),
    then ``extra_columns_mm`` (N, 3, e) (e.g. plate placements) as given."""
    p = np.asarray(params15, float)
    angles = np.asarray(angles_deg, float).reshape(-1, 3)
    jac, w = _pose_terms(p, angles, station.encoders.counts_per_turn)
    encoder_deg = wrap_deg(angles - p[ZERO])  # each encoder's own angle, as ArmModel reads it
    cols = [jac, terms_jacobian(p, angles, encoder_deg, terms, jac)]  # the zeros' columns are mm per deg
    if extra_columns_mm is not None:
        cols.append(np.asarray(extra_columns_mm, float))
    return np.einsum("kji,kjp->kip", np.linalg.cholesky(w), np.concatenate(cols, axis=2))


def term_prior(station: StationConfig, n_terms: int, n_extra: int = 0) -> np.ndarray:
    """The prior information of :func:`whitened_columns`' parameters: the station's tolerances (the
    fit's prior), the encoder prior on each coefficient, none on the extra columns."""
    n = len(_SCALE) + 2 * n_terms
    out = np.zeros((n + n_extra, n + n_extra))
    out[: len(_SCALE), : len(_SCALE)] = _prior(station, "tolerances")
    out[len(_SCALE): n, len(_SCALE): n] = np.eye(2 * n_terms) / PRIOR_SIGMA_DEG ** 2
    return out


def term_hold(station: StationConfig, params15: np.ndarray, angles_deg: np.ndarray, term: tuple[int, int],
              placement_columns_mm: np.ndarray | None = None) -> TermHold:
    """:class:`TermHold` of ``term`` (joint 1..3, harmonic 1..2) at poses of joint angles
    ``angles_deg`` (N, 3) of the arm ``params15``, their readings weighted as a plan weighs them.

    ``placement_columns_mm`` (N, 3, 4 S): each extra plate setup's placement columns
    (:func:`calibrate.setups.placement_columns_mm`, zero on the other setups' poses), fitted
    alongside with no prior, as the fit carries them."""
    term = (int(term[0]), int(term[1]))
    whitened = whitened_columns(station, params15, angles_deg, (term,), placement_columns_mm)
    flat = whitened.reshape(-1, whitened.shape[2])
    cov = np.linalg.pinv(term_prior(station, 1, flat.shape[1] - len(_SCALE) - 2) + flat.T @ flat)
    k = len(_SCALE)
    sd = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = (cov / np.outer(sd, sd))[k: k + 2, :k]
    top = np.argmax(np.abs(corr), axis=1)
    frac = 1.0 - np.diag(cov)[k: k + 2] / PRIOR_SIGMA_DEG ** 2
    return TermHold(term, (float(frac[0]), float(frac[1])), (PARAM_NAMES[top[0]], PARAM_NAMES[top[1]]),
                    (float(corr[0, top[0]]), float(corr[1, top[1]])))
