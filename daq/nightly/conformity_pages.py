"""What the certificate, the report and the web console show of the three-outcome decision and of
the interim checks: HTML sections and the control chart (one place for all three)."""

from __future__ import annotations

import html
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from calibrate.conformity import Conformity
from calibrate.control import ControlVerdict
from daq.nightly.figures import fixed_figure
from daq.nightly.verification_model import VerificationRecord

CHECKS_PLOT = "interim_checks.png"
BAR_CHECKS_PLOT = "interim_bar_checks.png"


def _esc(v: Any) -> str:
    return html.escape(str(v), quote=True)


def decision_sentence(v: VerificationRecord) -> str:
    """The ISO 14253-1 decision of a verification in one sentence, or "" for a result
    stored before verifications decided with three outcomes."""
    conf = v.conformity
    if conf is None:
        return ""
    words = Conformity(conf.decision).words()
    g = conf.governing
    gov = "" if g is None else (f", governed by the {g.kind} {g.what}: {g.value_mm:.3f} mm against "
                                f"MPE {g.mpe_mm:.3f} mm with U = {g.U_mm:.3f} mm (k = 2)")
    why = "".join(f"; {r}" for r in conf.reasons)
    return f"Decision (ISO 14253-1): {words}{gov}{why}."


def conformity_html(v: VerificationRecord | None) -> str:
    """The certificate's statement of the decision with three outcomes, its U and the repeatability."""
    if v is None or v.conformity is None:
        return ""
    rep = v.repeatability
    rep_txt = ("not known (no repeated seating and no articulation test)" if rep is None else
               f"σ = {rep.u_mm:.4f} mm (k = 1) from {_esc(rep.source)}, {rep.dof} degrees of freedom")
    bar = v.bar
    bar_txt = ""
    if bar is not None:
        when = "entered" if bar.temperature_entered else "not entered: the middle of the allowed range"
        rows = "".join(f"<tr><td>{_esc(p.position)}</td><td>{p.n_a} / {p.n_b}</td>"
                       f"<td>{p.measured_mm:.4f}</td><td>{p.e_mm:+.4f}</td><td>{p.mpe_mm:.3f}</td>"
                       f"<td>{p.U_mm:.4f}</td></tr>" for p in bar.positions)
        bar_txt = (f"<p>Independent artefact: {_esc(bar.kind.replace('_', ' '))} {_esc(bar.artefact)}, "
                   f"{bar.calibrated_length_mm:.4f} mm at 20 °C (certificate {_esc(bar.certificate or 'not named')}), "
                   f"at {bar.temperature_c:.1f} °C ({when}); σ (k = 1): calibration {bar.u_cal_mm:.4f} mm, temperature "
                   f"{bar.u_thermal_mm:.4f} mm, repeatability {bar.u_repeat_mm:.4f} mm.</p>"
                   "<table id=bar-test><tr><th>position</th><th>seatings A / B</th><th>measured (mm)</th>"
                   f"<th>E (mm)</th><th>MPE_E (mm)</th><th>U (k = 2, mm)</th></tr>{rows}</table>")
    vol = v.volume
    allowed = "" if vol is None or not vol.allowed_for else (
        "<p id=volume-allowance>The prediction over the volume the test did not measure allows for the encoders' "
        f"{_esc('; '.join(vol.allowed_for))}: the calibration's poses could not hold them, so each is taken at the "
        "datasheet's bound (its U carries them).</p>")
    return (f"<section class=keep><h2>Decision with three outcomes</h2><p id=conformity>"
            f"{_esc(decision_sentence(v))}</p><p>Conforms: every test value within MPE − U; does not conform: one "
            f"beyond MPE + U; not proven: otherwise. U (k = 2) of each test value is the test's: the plate's holes "
            f"and gauge blocks (or the bar's certificate and temperature) and the arm's repeatability, "
            f"{rep_txt}.</p>{allowed}{bar_txt}</section>")


def checks_html(checks: Sequence[tuple[str, ControlVerdict]], figure_html: str, replaced_out: Sequence[str] = (),
                replaced_label: str | None = None, title: str = "Interim checks") -> str:
    """The interim checks since the calibration came into service: a note for each out of control,
    and the chart; and a note of the checks of the calibration it replaced that were out of control
    (the first certificate after them)."""
    before = ("" if not replaced_out else
              f"<p class='verdict fail' id=replaced-out-of-control>NOTE: interim checks of the calibration this one "
              f"replaced ({_esc(replaced_label or 'the previous one')}) were out of control: "
              + "; ".join(_esc(x) for x in replaced_out) + "</p>")
    if not checks:
        return (f"<section class=keep><h2>{_esc(title)}</h2>" + before + "<p id=interim-checks>No interim check was "
                "made with this calibration (armcal check).</p></section>")
    out = [(when, v) for when, v in checks if not v.in_control]
    note = (f"<p class='verdict fail' id=checks-out-of-control>NOTE: {len(out)} of {len(checks)} interim checks "
            "were out of control: " + "; ".join(f"{_esc(when[:10])}: {_esc(v.words())}" for when, v in out)
            + "</p>") if out else f"<p id=interim-checks>{len(checks)} interim checks, every one in control.</p>"
    return f"<section class=keep><h2>{_esc(title)}</h2>{before}{note}{figure_html}</section>"


def banner_html(lines: Sequence[str]) -> str:
    """The web console's banner for checks out of control (empty when none)."""
    if not lines:
        return ""
    return ("<div class=banner id=check-banner role=alert>Interim check OUT OF CONTROL: "
            + "; ".join(_esc(x) for x in lines) + ". A person decides on recalibration.</div>")


def plot_checks(checks: Sequence[tuple[str, ControlVerdict]], label: str = "check value (RMS from the holes)",
                title: str = "Interim checks") -> Figure:
    """The control chart: every check's value, the Shewhart limits and centre, and the EWMA with its
    limits, checks out of control marked."""
    fig = fixed_figure(8, 3.8, left_in=0.85, right_in=0.2, top_in=0.4, bottom_in=0.9)
    ax = fig.subplots()
    x = np.arange(1, len(checks) + 1)
    values = np.array([v.value_mm for _, v in checks])
    bad = np.array([not v.in_control for _, v in checks], dtype=bool)
    ax.plot(x, values, "-o", color="tab:blue", ms=4, lw=1, label=label)
    if bad.any():
        ax.scatter(x[bad], values[bad], s=40, color="tab:red", marker="x", zorder=3, label="out of control")
    judged = [(i + 1, v) for i, (_, v) in enumerate(checks) if v.limits]
    if judged:
        ref = judged[-1][1]
        lines = (ref.centre_mm, ref.lcl_mm, ref.ucl_mm, ref.ewma_lcl_mm, ref.ewma_ucl_mm)
        centre, lcl, ucl, elcl, eucl = (float("nan") if v is None else v for v in lines)
        ax.axhline(centre, color="0.4", lw=0.8, label="centre (first five checks)")
        for lim in (lcl, ucl):
            ax.axhline(lim, color="k", ls="--", lw=1)
        ax.plot([i for i, _ in judged], [float("nan") if v.ewma_mm is None else v.ewma_mm for _, v in judged], color="tab:orange", lw=1.2,
                label="EWMA (λ = 0.2)")
        for lim in (elcl, eucl):
            ax.axhline(lim, color="tab:orange", ls=":", lw=1)
    ax.set_xticks(x, [when[:10] for when, _ in checks], rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("mm")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(f"{title}: Shewhart limits (dashed, ±3σ) and EWMA limits (dotted)")
    return fig
