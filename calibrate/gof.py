"""Whether the data fit the model: χ² of the whitened residuals, where an excess sits, what it likely is.

A weighted fit's residuals are whitened by each pose's covariance under the
noise model (the joints' quantisation, any measured joint noise, the plate),
so when the model holds their sum of squares is a χ² with ``dof = 3 L - p``
degrees of freedom: ``L`` distinct locations (repeated poses at one location
count once, :func:`location_multiplicity`) and ``p`` the effective number of
parameters the data determine (the trace of the fit's hat matrix: a
parameter the prior holds counts less than one).

:func:`goodness_of_fit` reports χ²/dof and its probability (the upper tail
of the χ² distribution: :func:`scipy.special.chdtrc`, the function behind
``scipy.stats.chi2.sf``, without importing all of ``scipy.stats``), overall and per
session, plate height and elbow, and when it is improbable
(:data:`P_IMPROBABLE`) says which group carries the excess and what it
likely is:

* a whole session whose residuals share a z offset matching a gauge-block
  step: the session was tagged at the wrong height (``session_height``);
* a moved plate, a probe changed from one pose on, an encoder's harmonic:
  one of the targeted tests of :mod:`calibrate.systematic` explains the
  excess (``plate_moved``, ``probe_changed``, ``encoder_error``; a
  significant one fails the fit even when the χ² as a whole is probable);
* a session whose residuals lie along the probe's axis: a different probe
  (``mixed_probes``);
* one session, height or elbow that does not fit with the others
  (``group``);
* an excess spread evenly over every group: noise above what the noise
  model allows (``noise``), with the joint noise it implies, or, when the
  fit held parameters at nominal, those parameters (``model``).

Both session checks are linear: the fit's Jacobian (prior rows included) is
projected out of the regressor of the suspected error (a shift of the
session's targets in z, a change of its probe length), so the figure is
what refitting with that one error free would gain.  Pure numpy and scipy.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import chdtrc

from calibrate.repeats import row_groups
from calibrate.systematic import SYSTEMATIC_CAUSES, Finding

#: a fit whose χ² is less probable than this under the noise model is improbable: stored, never promoted
P_IMPROBABLE = 1e-3
#: a group carries the excess when it is improbable by itself and the poses without it are not
#: more than this many times improbable per degree of freedom
GROUP_SHARE = 0.5
#: a session offset matches a gauge-block step within this fraction of the step
STEP_MATCH = 0.25
#: fewest poses of a session for the session checks
MIN_SESSION_POSES = 3

CAUSES = ("", "noise", "session_height", "mixed_probes", "group", "model", *SYSTEMATIC_CAUSES)
#: causes that name a whole session, a setup or the whole set: they are the decision before any pose
#: outlier (a session that is off shows as many outliers, never as one pose)
WHOLE_SET_CAUSES = frozenset({"session_height", "mixed_probes", *SYSTEMATIC_CAUSES})


@dataclass(frozen=True)
class PoseTags:
    """Who and where each pose is, for the per-group figures (length N each; None: not known).

    ``sessions`` are session ids, ``heights_mm`` the tagged plate heights,
    ``elbows`` ``"up"``/``"down"``, ``holes`` the hole labels, ``probes``
    the probe id each pose was taken with, ``pose_ids`` the stored poses' ids
    (for the words), ``temperatures_c`` the temperature of each pose's session
    (:mod:`calibrate.thermal`), ``plate_setups`` the plate setup of each pose's session
    (:mod:`calibrate.setups`).
    """

    sessions: Sequence[int | None] | None = None
    heights_mm: Sequence[float | None] | None = None
    elbows: Sequence[str | None] | None = None
    holes: Sequence[str | None] | None = None
    probes: Sequence[str | None] | None = None
    pose_ids: Sequence[int | None] | None = None
    temperatures_c: Sequence[float | None] | None = None  # each pose's session temperature (°C)
    plate_setups: Sequence[int | None] | None = None  # each pose's session's plate setup (calibrate.setups)

    def subset(self, rows: Sequence[int]) -> PoseTags:
        """The tags of the poses ``rows``."""
        return PoseTags(**{f.name: None if getattr(self, f.name) is None else [getattr(self, f.name)[i] for i in rows]
                           for f in dataclasses.fields(self)})

    def column(self, name: str, n: int) -> list:
        values = getattr(self, name)
        if values is None:
            return [None] * n
        out = list(values)
        if len(out) != n:
            raise ValueError(f"{name}: {len(out)} values for {n} poses")
        return out


def location_keys(targets_m: np.ndarray, elbows: Sequence[str | None]) -> list[tuple]:
    """One key per pose naming its location: the target rounded to 1 µm and the elbow."""
    t = np.round(np.asarray(targets_m, float).reshape(-1, 3) * 1e6).astype(np.int64)
    return [(int(a), int(b), int(c), e) for (a, b, c), e in zip(t, elbows)]


def location_groups(targets_m: np.ndarray, elbows: Sequence[str | None]) -> tuple[np.ndarray, int]:
    """(group index (N,), number of locations): :func:`location_multiplicity`'s groups of
    :func:`location_keys`, numbered in order of first appearance, in one sort (no key per pose)."""
    t = np.round(np.asarray(targets_m, float).reshape(-1, 3) * 1e6).astype(np.int64)
    codes = {x: i for i, x in enumerate(dict.fromkeys(elbows))}  # in order of first appearance
    e = np.fromiter(map(codes.__getitem__, elbows), dtype=np.int64, count=len(t))
    return row_groups(np.column_stack([t, e]))


def location_multiplicity(keys: Sequence[tuple]) -> tuple[np.ndarray, np.ndarray]:
    """(group index (N,), copies of each pose's location (N,)): poses at one location share an index."""
    index: dict[tuple, int] = {}
    groups = np.array([index.setdefault(k, len(index)) for k in keys], dtype=int)
    counts = np.bincount(groups, minlength=len(index)) if len(groups) else np.zeros(0, int)
    return groups, counts[groups] if len(groups) else np.zeros(0, int)


@dataclass(frozen=True)
class GroupFit:
    """χ² of one session, height or elbow."""

    kind: str  # "session", "height", "elbow"
    key: str
    n_poses: int
    chi2: float
    dof: float
    p_value: float

    @property
    def chi2_per_dof(self) -> float:
        return self.chi2 / self.dof if self.dof > 0 else float("nan")

    def name(self) -> str:
        if self.kind == "session":
            return f"session {self.key}"
        if self.kind == "height":
            return f"the poses at {self.key} mm"
        return f"the poses with the elbow {self.key}"

    def to_dict(self) -> dict:
        return {"kind": self.kind, "key": self.key, "n_poses": self.n_poses, "chi2": self.chi2,
                "dof": self.dof, "chi2_per_dof": self.chi2_per_dof, "p_value": self.p_value}


@dataclass(frozen=True)
class SessionShift:
    """What freeing one error of one session would gain (the linear session checks)."""

    session: str
    kind: str  # "z_mm" (its targets shifted in z), "probe_mm" (its probe longer), "probe_from_mm" (from it on)
    value_mm: float
    chi2_gain: float
    n_poses: int


@dataclass(frozen=True)
class GoodnessOfFit:
    """χ² of a fit's whitened residuals and where an excess sits."""

    chi2: float
    dof: float
    p_value: float
    groups: tuple[GroupFit, ...]
    cause: str = ""
    advice: str = ""
    noise_factor: float = 1.0  # sqrt(chi2/dof): how much larger than the noise model the residuals are
    shifts: tuple[SessionShift, ...] = ()
    findings: tuple[Finding, ...] = ()  # the targeted tests (calibrate.systematic), significant or not

    @property
    def chi2_per_dof(self) -> float:
        return self.chi2 / self.dof if self.dof > 0 else float("nan")

    @property
    def improbable(self) -> bool:
        return bool(self.dof > 0 and self.p_value < P_IMPROBABLE)

    @property
    def systematic(self) -> bool:
        """A targeted test found an error the model lacks (an encoder's harmonic, a moved plate, a changed
        probe), whether or not the χ² as a whole is improbable."""
        return any(f.significant for f in self.findings)

    @property
    def fails(self) -> bool:
        """Not to be trusted: the χ² is improbable or a targeted test found an error the model lacks."""
        return self.improbable or self.systematic

    def to_dict(self) -> dict:
        return {
            "chi2": self.chi2, "dof": self.dof, "chi2_per_dof": self.chi2_per_dof, "p_value": self.p_value,
            "improbable": self.improbable, "systematic": self.systematic, "fails": self.fails,
            "p_limit": P_IMPROBABLE, "cause": self.cause, "advice": self.advice,
            "noise_factor": self.noise_factor, "groups": [g.to_dict() for g in self.groups],
            "shifts": [{"session": s.session, "kind": s.kind, "value_mm": s.value_mm, "chi2_gain": s.chi2_gain,
                        "n_poses": s.n_poses} for s in self.shifts],
            "findings": [f.to_dict() for f in self.findings],
        }


@dataclass(frozen=True)
class SessionChecks:
    """What the linear checks of one fit found: the session shifts and the targeted tests."""

    shifts: tuple[SessionShift, ...] = ()
    findings: tuple[Finding, ...] = ()


def chi2_p_value(chi2: float, dof: float) -> float:
    """Upper-tail probability of ``chi2`` for ``dof`` degrees of freedom (1.0 when dof <= 0)."""
    if dof <= 0 or not np.isfinite(chi2):
        return 1.0 if dof <= 0 else 0.0
    return float(chdtrc(dof, chi2))


def _group_fits(per_pose_chi2: np.ndarray, dof_per_pose: np.ndarray, tags: PoseTags) -> list[GroupFit]:
    n = len(per_pose_chi2)
    out: list[GroupFit] = []
    for kind, column in (("session", "sessions"), ("height", "heights_mm"), ("elbow", "elbows")):
        values = tags.column(column, n)
        keys = sorted({v for v in values if v is not None}, key=lambda v: (str(type(v)), v))
        if len(keys) < 2 and kind != "height":
            continue
        for key in keys:
            rows = np.array([v == key for v in values])
            c, d = float(per_pose_chi2[rows].sum()), float(dof_per_pose[rows].sum())
            label = f"{key:g}" if isinstance(key, float) else str(key)
            out.append(GroupFit(kind, label, int(rows.sum()), c, d, chi2_p_value(c, d)))
    return out


def _projected_gain(q: np.ndarray, r: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """(best coefficient, χ² gain) of adding regressor ``w`` to the fit whose Jacobian has the
    orthonormal column basis ``q``, at residuals ``r`` (r = data - model, both whitened; prior
    rows included)."""
    w_perp = w - q @ (q.T @ w)
    norm2 = float(w_perp @ w_perp)
    if norm2 <= 1e-12 * max(float(w @ w), 1e-300):
        return 0.0, 0.0
    coef = float(w_perp @ r) / norm2
    return coef, coef * coef * norm2


def session_shifts(jac: np.ndarray, r: np.ndarray, weights: np.ndarray, probe_dir_mm: np.ndarray,
                   sessions: Sequence[int | None]) -> list[SessionShift]:
    """The linear session checks: per session, the z shift of its targets and the change of its
    probe length that would fit best, and per session the change of probe length from it on
    (sessions in id order: the probe changed before it), with their χ² gains.

    Parameters
    ----------
    jac : ndarray, shape (R, k)
        Jacobian of the objective's residuals (whitened data rows, then prior rows).
    r : ndarray, shape (R,)
        The objective's residuals at the fit.
    weights : ndarray, shape (N, 3, 3)
        The whitening matrices (1/mm).
    probe_dir_mm : ndarray, shape (N, 3)
        d tip / d probe length at each pose (mm per mm).
    sessions : sequence of length N
        Session of each pose.
    """
    n = len(sessions)
    out: list[SessionShift] = []
    keys = sorted({s for s in sessions if s is not None})
    if len(keys) < 2:
        return out
    q, _ = np.linalg.qr(jac)
    zdir = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (n, 3))
    # r = W (target - tip): a tag v too high in z (the target above the real tip) adds W e_z v;
    # a probe v longer than the model's puts the target (the real tip) at +(dtip/dl) v

    def check(key: str, kind: str, rows: np.ndarray, d: np.ndarray) -> None:
        if rows.sum() < MIN_SESSION_POSES or rows.sum() == n:
            return
        reg = np.where(rows[:, None], np.einsum("nij,nj->ni", weights, d), 0.0).ravel()
        coef, gain = _projected_gain(q, r, np.concatenate([reg, np.zeros(len(r) - reg.size)]))
        out.append(SessionShift(key, kind, coef, gain, int(rows.sum())))

    session = np.array([-1 if s is None else keys.index(s) for s in sessions])
    for k, key in enumerate(keys):
        check(str(key), "z_mm", session == k, zdir)
        check(str(key), "probe_mm", session == k, probe_dir_mm)
        if k:  # the probe changed before this session: it and every later one
            check(str(key), "probe_from_mm", session >= k, probe_dir_mm)
    return out


def _steps_mm(heights_mm: Sequence[float]) -> list[float]:
    h = sorted({float(v) for v in heights_mm})
    return sorted({b - a for i, a in enumerate(h) for b in h[i + 1:]})


def _matching_step(value_mm: float, steps: list[float]) -> float | None:
    for s in steps:
        for sign in (1.0, -1.0):
            if abs(value_mm - sign * s) <= STEP_MATCH * s:
                return sign * s
    return None


def goodness_of_fit(
    r_data: np.ndarray,
    multiplicity: np.ndarray,
    p_effective: float,
    tags: PoseTags | None = None,
    *,
    checks: SessionChecks | None = None,
    plate_heights_mm: Sequence[float] = (),
    joint_noise: str = "",
    held: Sequence[str] = (),
) -> GoodnessOfFit:
    """χ² of whitened residuals, its probability, per group, and the likely cause of an excess.

    Parameters
    ----------
    r_data : ndarray, shape (3N,) or (N, 3)
        Whitened data residuals (the weights already divided by the square
        root of each location's multiplicity).
    multiplicity : ndarray, shape (N,)
        Copies of each pose's location (1 for a pose taken once).
    p_effective : float
        Effective number of parameters the data determine.
    tags : PoseTags, optional
        Sessions, heights and elbows for the per-group figures.
    checks : SessionChecks, optional
        The linear session checks (:func:`session_shifts`) and the targeted tests of
        :mod:`calibrate.systematic` (a significant one names its cause even when the χ² as a
        whole is probable).
    plate_heights_mm : sequence of float
        The gauge-block heights (their differences are the steps a session may be mis-tagged by).
    joint_noise : str
        Words for the noise model in use (``"quantisation"``, ``"quantisation and the measured
        spreads"``), for the advice.
    held : sequence of str
        Parameters the fit held at nominal (its parameter set): an even excess may be them.
    """
    checks = SessionChecks() if checks is None else checks
    shifts, findings = checks.shifts, checks.findings
    r3 = np.asarray(r_data, float).reshape(-1, 3)
    n = len(r3)
    mult = np.asarray(multiplicity, float).reshape(n)
    per_pose = np.sum(r3 * r3, axis=1)
    n_loc = float(np.sum(1.0 / mult)) if n else 0.0
    dof = 3.0 * n_loc - float(p_effective)
    chi2 = float(per_pose.sum())
    p = chi2_p_value(chi2, dof)
    # each pose's share of the degrees of freedom: its location's 3 less its share of the parameters
    dof_per_pose = (3.0 / mult) * (dof / (3.0 * n_loc)) if n_loc > 0 else np.zeros(n)
    groups = tuple(_group_fits(per_pose, dof_per_pose, tags or PoseTags()))
    factor = float(np.sqrt(max(chi2 / dof, 1.0))) if dof > 0 else 1.0
    gof = GoodnessOfFit(chi2, dof, p, groups, noise_factor=factor, shifts=tuple(shifts), findings=tuple(findings))
    if gof.improbable:
        cause, advice = _diagnose(gof, chi2, dof, list(shifts), plate_heights_mm, joint_noise, tuple(held))
    elif gof.systematic:
        cause, advice = _systematic_advice(gof, max(gof.findings, key=_gain_if_significant))
    else:
        return gof
    return dataclasses.replace(gof, cause=cause, advice=advice)


def _gain_if_significant(f: Finding) -> float:
    return f.chi2_gain if f.significant else -1.0


ADVICE = {
    "encoder_error": "the encoder's error is not in the model: have the encoder checked or replaced (its datasheet "
                     "allows up to 0.5° of such error), or exclude the joint's worst range",
    "plate_moved": "check the plate's clamping, then capture the sessions again on one clamping or exclude "
                   "those taken on the other",
    "probe_changed": "record every probe change (set the probe in use in the configuration before capturing), "
                     "then fit the poses of one probe only, or exclude those taken before the change",
}


def _systematic_advice(gof: GoodnessOfFit, f: Finding, head: str = "") -> tuple[str, str]:
    """The cause and advice of a significant finding (``head``: the χ² in words when it is improbable)."""
    what = head or (f"the poses fit the noise model as a whole (χ²/dof {gof.chi2_per_dof:.3g}, probability "
                    f"{gof.p_value:.2g}), but a targeted test finds an error the model lacks")
    return f.cause, (f"{what}; {f.words} (χ² gain {f.chi2_gain:.1f} for {f.terms} term{'s' if f.terms > 1 else ''}, "
                     f"probability {f.p_value:.2g} over {f.tests} alternatives); {ADVICE[f.cause]}; not promoted")


def _diagnose(gof: GoodnessOfFit, chi2: float, dof: float, shifts: list[SessionShift],
              plate_heights_mm: Sequence[float], joint_noise: str, held: tuple[str, ...] = ()) -> tuple[str, str]:
    head = (f"the poses do not fit the model: χ²/dof {chi2 / dof:.3g} on {dof:.0f} degrees of freedom "
            f"(probability {gof.p_value:.2g} under the noise model, limit {P_IMPROBABLE:g})")
    excess = chi2 - dof
    steps = _steps_mm(plate_heights_mm)
    # 1. a session tagged at the wrong height: its z shift matches a gauge-block step and explains the excess
    for s in sorted((s for s in shifts if s.kind == "z_mm"), key=lambda s: -s.chi2_gain):
        step = _matching_step(s.value_mm, steps)
        if step is not None and s.chi2_gain >= GROUP_SHARE * excess:
            where = "high" if step > 0 else "low"
            return "session_height", (
                f"{head}; session {s.session} ({s.n_poses} poses) carries it: its residuals share a z offset of "
                f"{s.value_mm:+.1f} mm, one gauge-block step ({abs(step):g} mm), so it was most likely tagged at the "
                f"wrong height ({abs(step):g} mm too {where}): check its gauge block and re-tag or exclude the "
                "session")
    # 2. the plate moved, the probe changed from a pose on, an encoder's harmonic: a targeted test
    #    explains the excess (the best of them, when it is at least as large as a session's probe check)
    probe_gain = max((s.chi2_gain for s in shifts if s.kind == "probe_mm"), default=0.0)
    for f in sorted(gof.findings, key=lambda f: -f.chi2_gain):
        if f.significant and f.chi2_gain >= GROUP_SHARE * excess and (f.cause != "probe_changed"
                                                                      or f.chi2_gain >= probe_gain):
            return _systematic_advice(gof, f, head)
    # 3. a session taken with another probe: its residuals lie along the probe's axis
    for s in sorted((s for s in shifts if s.kind in ("probe_mm", "probe_from_mm")), key=lambda s: -s.chi2_gain):
        if s.chi2_gain >= GROUP_SHARE * excess and abs(s.value_mm) >= 0.2:
            longer = "longer" if s.value_mm > 0 else "shorter"
            who = (f"session {s.session} ({s.n_poses} poses) carries it: its residuals fit a probe "
                   f"{abs(s.value_mm):.2f} mm {longer} than the other sessions'" if s.kind == "probe_mm" else
                   f"the poses from session {s.session} on ({s.n_poses} poses) carry it: they fit a probe "
                   f"{abs(s.value_mm):.2f} mm {longer} than the sessions before, so the probe was changed (or "
                   f"knocked) before session {s.session}")
            return "mixed_probes", (
                f"{head}; {who}; the poses mix probes: fit the poses of one probe only (set the probe in "
                "use in the configuration: each session records it) or exclude the sessions of the old one")
    # 4. one group that does not fit with the others
    bad = [g for g in gof.groups if g.p_value < P_IMPROBABLE]
    for g in sorted(bad, key=lambda g: -(g.chi2 - g.dof)):
        rest_chi2, rest_dof = chi2 - g.chi2, dof - g.dof
        if rest_dof > 0 and (g.chi2 - g.dof) >= GROUP_SHARE * excess and rest_chi2 / rest_dof <= 0.5 * (chi2 / dof):
            return "group", (
                f"{head}; {g.name()} ({g.n_poses} poses) carries it: χ²/dof {g.chi2_per_dof:.3g} against "
                f"{rest_chi2 / rest_dof:.3g} for the others; check those poses' tags (hole, height, elbow) and "
                "the probe they were taken with")
    # 5. spread evenly: noise above what the noise model allows
    noise = joint_noise or "the joints' quantisation"
    if held:
        return "model", (
            f"{head}, evenly over the sessions, heights and elbows: the residuals are {gof.noise_factor:.2g} times "
            f"what {noise} explains; the fit held {', '.join(held)} at nominal, and an arm whose "
            "real values differ leaves exactly such an excess: fit them (the full parameter set), or, if it "
            "persists, the joints read noise above quantisation")
    return "noise", (
        f"{head}, evenly over the sessions, heights and elbows: the residuals are {gof.noise_factor:.2g} times "
        f"what {noise} explains, so the joints read noise above quantisation (encoder jitter, backlash, the "
        "tip's seating); the fit is weighted with the noise the residuals show and its ± widened, but it "
        "is not promoted until the noise is measured: capture through the daemon (it stores each pose's "
        "count spread) or find the source of the noise")
