"""The texts of armcal calibrate and armcal compare, from the fit's typed record."""

from daq.cli.data_cmds import RunHeadline, format_report
from daq.cli.nightly_cmds import format_comparison
from daq.store.record import FitRecord, ParameterRecord, VolumeFigures

FIT = FitRecord(method="lm", params="full", n_poses=30, rms_nominal_m=(0.004, 0.005, 0.002),
                rms_estimated_m=(0.0003, 0.0005, 0.0005), improvement_pct=(92.5, 90.0, 75.0),
                sum_rms_nominal_m=0.011, sum_rms_estimated_m=0.0013, sum_improvement_pct=88.2,
                holdout_sum_rms_m=0.0015, holdout_note="5-fold cross-validation", iterations=6, evaluations=11,
                elapsed_s=0.0021, final_cost=82.683, final_cost_unit="chi^2", converged=True, optimality_gap=3.5e-20,
                volume_uncertainty_mm=VolumeFigures(max=0.427, mean=0.3), volume_limit_mm=1.5,
                notes=("alpha3: held at nominal",),
                parameters={"a0": ParameterRecord(value=-0.5087, nominal=-0.51, std=0.00036, unit="m",
                                                  identified=True, data_fraction=0.995),
                            "alpha3": ParameterRecord(value=0.0, nominal=0.0, unit="deg", data_fraction=0.0)})


def test_the_calibration_report_states_the_fit_and_the_decision():
    text = format_report(FIT, RunHeadline(calibration_id=3, promoted=False, promotion_reason="not better"))
    lines = text.splitlines()
    assert lines[0] == "calibration 3: method lm, parameter set full, 30 poses"
    assert "RMS x (mm)            4.0000      0.3000        92.5 %" in lines
    assert "held-out ΣRMS (mm): 1.5000  (5-fold cross-validation)" in lines
    assert "iterations 6, evaluations 11, final cost 82.683 chi^2, time 2.1 ms" in lines
    assert "working volume tip σ: max 0.427 mm, mean 0.300 mm (limit 1.5 mm)" in lines
    assert "a0        mm        -510.00000    -508.70000     0.36000      0.995  yes" in lines
    assert "alpha3    deg          0.00000       0.00000           -      0.000  no" in lines
    assert lines[-3:] == ["note: alpha3: held at nominal", "", "calibration 3 stored, not active: not better"]


def test_a_figure_a_report_did_not_record_is_a_dash():
    bare = FitRecord(method="pso", n_poses=4, rms_nominal_m=(0.004,) * 3, rms_estimated_m=(0.001,) * 3,
                     improvement_pct=(None,) * 3, sum_rms_nominal_m=0.007)
    text = format_report(bare, RunHeadline(calibration_id=1, promoted=True, promotion_reason="first"))
    assert "held-out ΣRMS: not available: too few poses" in text and "time - ms" in text
    table = format_comparison([FIT, bare]).splitlines()
    assert table[0].split() == ["lm", "pso"]
    assert [r for r in table if r.startswith("improvement x")] == ["improvement x".ljust(22) + "92.5 %".rjust(11)
                                                                    + "-".rjust(11)]
    assert next(r for r in table if r.startswith("final cost")).split()[-2:] == ["82.683", "-"]
    assert table[-1] == "30 poses, parameter set full; lowest held-out error: lm"
