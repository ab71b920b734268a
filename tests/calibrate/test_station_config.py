"""Station configuration from TOML: a bad plate is refused naming the field."""

import pytest

from calibrate.errors import ConfigError
from calibrate.station import plate_hole
from daq.settings import load_settings


@pytest.mark.parametrize(
    "line,field,fragment",
    [
        ('columns = ""', "station.plate.columns", "distinct letters"),
        ('columns = "AAB"', "station.plate.columns", "distinct letters"),
        ('columns = "A1"', "station.plate.columns", "distinct letters"),
        ("heights_mm = []", "station.plate.heights_mm", "at least one plate height"),
        ("heights_mm = [0, -5]", "station.plate.heights_mm", "not negative"),
        ("heights_mm = [0, 40, 40]", "station.plate.heights_mm", "distinct"),
    ],
)
def test_bad_plate_is_a_config_error_naming_the_field(tmp_path, line, field, fragment):
    path = tmp_path / "station.toml"
    path.write_text(f"[station.plate]\n{line}\n")
    with pytest.raises(ConfigError, match=fragment) as info:
        load_settings(path)
    assert f"'{field}'" in str(info.value)


def test_lower_case_columns_name_the_same_holes(tmp_path):
    path = tmp_path / "station.toml"
    path.write_text('[station.plate]\ncolumns = "abc"\n')
    plate = load_settings(path).station.plate
    assert plate.columns == "ABC"
    assert plate_hole(plate, "c7", 0).label == "C7"


def test_a_station_that_is_not_a_table_names_station(tmp_path):
    from calibrate.station import station_from_mapping

    with pytest.raises(ConfigError, match=r"invalid field 'station':"):
        station_from_mapping(3, source="x.toml")


# ------------------------------------------- every value finite, typed, ordered

@pytest.mark.parametrize(
    "toml,field",
    [
        ("[station.arm]\na2_m = nan\n", "station.arm.a2_m"),
        ("[station.arm]\nalpha1_deg = inf\n", "station.arm.alpha1_deg"),
        ("[station.arm]\njoint_limits_deg = [[-170, 170], [120, -120], [-170, 170]]\n", "station.arm.joint_limits_deg"),
        ("[station.arm]\njoint_limits_deg = [[-170, 170], [-120, nan], [-170, 170]]\n", "station.arm.joint_limits_deg.1.1"),
        ("[station.arm]\nd1_m = true\n", "station.arm.d1_m"),
        ("[station.arm]\nd1_m = '0.1'\n", "station.arm.d1_m"),
        ("[station.encoders]\nzeros_deg = [-180, nan, -180]\n", "station.encoders.zeros_deg.1"),
        ("[station.encoders]\ncounts_per_turn = 1024.0\n", "station.encoders.counts_per_turn"),
        ("[station.encoders]\nsigns = [true, 1, 1]\n", "station.encoders.signs.0"),
        ("[station.plate]\norigin_x_m = -inf\n", "station.plate.origin_x_m"),
        ("[station.plate]\norigin_y_m = nan\n", "station.plate.origin_y_m"),
        ("[station.plate]\npitch_m = inf\n", "station.plate.pitch_m"),
        ("[station.plate]\npitch_m = true\n", "station.plate.pitch_m"),
        ("[station.plate]\npitch_m = 0\n", "station.plate.pitch_m"),
        ("[station.plate]\nheights_mm = [nan, 40]\n", "station.plate.heights_mm.0"),
        ("[station.plate]\nhole_tolerance_m = nan\n", "station.plate.hole_tolerance_m"),
        ("[station.plate]\nrows = true\n", "station.plate.rows"),
        ("[station.plate]\norigin_x_m = 2.0\n", "station"),  # the plate out of the arm's reach
        ("[station.plates]\npitch_m = 0.02\n", "station.plates"),
    ],
)
def test_a_non_finite_mistyped_or_unordered_station_value_is_one_line_naming_it(tmp_path, toml, field):
    r = _predict_with(tmp_path, toml)
    assert r.returncode == 2 and r.stdout == "", r.stderr
    line = _one_line(r.stderr)
    assert f"invalid field '{field}'" in line


@pytest.mark.parametrize(
    "toml,field",
    [
        ("[armcal]\nsettle_timeout_s = inf\n", "settle_timeout_s"),
        ("[armcal]\nsettle_s = nan\n", "settle_s"),
        ("[armcal]\ntag_tolerance_mm = nan\n", "tag_tolerance_mm"),
        ("[armcal]\ntag_tolerance_nominal_mm = -1\n", "tag_tolerance_nominal_mm"),
        ("[armcal]\nrate_hz = true\n", "rate_hz"),
        ("[armcal]\nbaud = 115200.5\n", "baud"),
        ("[armcal]\nsettle_timeout_s = '10'\n", "settle_timeout_s"),
    ],
)
def test_a_non_finite_or_mistyped_setting_is_one_line_naming_it(tmp_path, toml, field):
    r = _predict_with(tmp_path, toml)
    assert r.returncode == 2 and r.stdout == ""
    assert f"invalid setting '{field}'" in _one_line(r.stderr)


@pytest.mark.parametrize("toml,name", [("[stations.plate]\npitch_m = 0.02\n", "stations"), ("db = 'x'\n", "db")])
def test_an_unknown_table_is_refused(tmp_path, toml, name):
    r = _predict_with(tmp_path, toml)
    assert r.returncode == 2 and f"unknown table or key '{name}'" in _one_line(r.stderr)


def test_a_toml_file_that_is_not_utf8_is_one_line(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes('[armcal]\nport = "/dev/ttyACM0"  # Gerät am Arm\n'.encode("latin-1"))
    r = _predict_with(tmp_path, config=path)
    assert r.returncode == 2 and "is not UTF-8 text" in _one_line(r.stderr)


def test_environment_numbers_take_ascii_digits_only(tmp_path):
    r = _predict_with(tmp_path, "", env={"ARMCAL_RATE_HZ": "１００"})
    assert r.returncode == 2 and "ARMCAL_RATE_HZ" in _one_line(r.stderr)


def test_the_default_station_and_a_good_override_still_load(tmp_path):
    r = _predict_with(tmp_path, "[station.arm]\na0_m = -0.512\njoint_limits_deg = [[-170, 170], [-120, 120], [-180, 180]]\n")
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[0] == "count1,count2,count3,x_m,y_m,z_m"


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _predict_with(tmp_path, toml: str = "", config=None, env=None):
    """``armcal predict --nominal`` with this configuration file (``main()``, as the console script runs it)."""
    from support import armcal_here

    if config is None:
        config = tmp_path / "station.toml"
        config.write_text(toml)
    counts = tmp_path / "c.csv"
    counts.write_text("count1,count2,count3\n512,600,700\n")
    return armcal_here("predict", "--nominal", "--config", config, "--csv", counts, env=env)


# ------------------------------------------- the lab's identities and environment

LAB_TOML = """
[station.identity]
lab = "Metrology lab, building 4"
arm_model = "ENC3 arm mk II"
arm_serial = "ARM-0042"
calibration_interval_days = 180

[station.plate]
id = "PL-17"
certificate = "DKD-K-12345 2026-03"
hole_tolerance_m = 10e-6

[station.gauge_blocks]
id = "GB-3"
certificate = "cal 2026-118"
tolerance_m = 2e-6

[station.environment]
temperature_c = 20.5
allowed_temperature_c = [19, 23]

[verification]
mpe_source = "manufacturer"
mpe_reference = "ENC3 arm datasheet rev C, table 4"

[nightly]
promote = "release"
certificates_dir = "/var/lib/armcal/certificates"
"""


def test_the_lab_identities_environment_and_nightly_mode_load(tmp_path):
    path = tmp_path / "lab.toml"
    path.write_text(LAB_TOML)
    s = load_settings(path)
    st = s.station
    assert (st.identity.lab, st.identity.arm_model, st.identity.arm_serial) == (
        "Metrology lab, building 4", "ENC3 arm mk II", "ARM-0042")
    assert st.identity.calibration_interval_days == 180
    assert (st.plate.id, st.plate.certificate, st.plate.hole_tolerance_m) == ("PL-17", "DKD-K-12345 2026-03", 10e-6)
    assert (st.gauge_blocks.id, st.gauge_blocks.tolerance_m) == ("GB-3", 2e-6)
    assert st.environment.temperature_c == 20.5 and st.environment.allowed_temperature_c == (19, 23)
    assert st.environment.outside(20.5) is None and "outside" in st.environment.outside(24.0)
    assert s.verification.mpe_source_words() == "the manufacturer's specification (ENC3 arm datasheet rev C, table 4)"
    assert s.nightly.promote == "release" and str(s.nightly.certificates_dir) == "/var/lib/armcal/certificates"


def test_the_defaults_say_the_mpes_are_user_stated_and_the_interval_a_year(tmp_path):
    s = load_settings(_empty(tmp_path))
    assert s.station.identity.calibration_interval_days == 365 and s.station.identity.lab is None
    assert s.station.gauge_blocks.tolerance_m == 2e-6 and s.station.plate.hole_tolerance_m == 10e-6
    assert s.verification.mpe_source_words().startswith("user stated")
    assert s.nightly.promote == "auto"


def _empty(tmp_path):
    path = tmp_path / "empty.toml"
    path.write_text("")
    return path


@pytest.mark.parametrize(
    "toml,field,fragment",
    [
        ("[station.identity]\narm_serial = 42\n", "station.identity.arm_serial", "string"),
        ("[station.identity]\nlab = \"\"\n", "station.identity.lab", "at least 1"),
        ("[station.identity]\nlab = \"a\\u001b[2Jb\"\n", "station.identity.lab", "control characters"),
        ("[station.identity]\ncalibration_interval_days = 0\n", "station.identity.calibration_interval_days", "greater"),
        ("[station.identity]\ncalibration_interval_days = 30.5\n", "station.identity.calibration_interval_days",
         "integer"),
        ("[station.identity]\noperator = \"ana\"\n", "station.identity.operator", "Extra"),
        ("[station.gauge_blocks]\ntolerance_m = -1e-6\n", "station.gauge_blocks.tolerance_m", "greater"),
        ("[station.gauge_blocks]\ntolerance_m = nan\n", "station.gauge_blocks.tolerance_m", "finite"),
        ("[station.environment]\nallowed_temperature_c = [25, 15]\n", "station.environment.allowed_temperature_c",
         "low < high"),
        ("[station.environment]\ntemperature_c = 293.15\n", "station.environment.temperature_c", "in °C"),
        ("[station.environment]\ntemperature_c = \"20\"\n", "station.environment.temperature_c", "number"),
        ("[verification]\nmpe_source = \"manufacturer\"\n", "verification", "mpe_reference"),
        ("[verification]\nmpe_source = \"datasheet\"\n", "verification.mpe_source", "manufacturer"),
        ("[nightly]\npromote = \"always\"\n", "nightly.promote", "release"),
        ("[nightly]\nschedule = \"02:30\"\n", "nightly.schedule", "Extra"),
    ],
)
def test_a_bad_identity_environment_mpe_source_or_nightly_field_is_one_line_naming_it(tmp_path, toml, field, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    with pytest.raises(ConfigError, match=fragment) as info:
        load_settings(path)
    assert f"'{field}'" in str(info.value)


def test_the_links_expansion_loads_and_a_bad_one_names_its_field(tmp_path):
    path = tmp_path / "thermal.toml"
    path.write_text("[station.thermal]\nreference_c = 20\n[station.thermal.expansion_ppm_per_k]\na0 = 11.5\na2 = 23.1\n")
    thermal = load_settings(path).station.thermal
    assert thermal.reference_c == 20 and thermal.expansion_ppm_per_k.vector() == (11.5, 0, 23.1, 0, 0, 0, 0, 0)
    assert load_settings(_empty(tmp_path)).station.thermal.expansion_ppm_per_k.vector() == (0.0,) * 8
    for toml, field in (("[station.thermal.expansion_ppm_per_k]\na1 = 500\n", "station.thermal.expansion_ppm_per_k.a1"),
                        ("[station.thermal.expansion_ppm_per_k]\nalpha1 = 1\n",
                         "station.thermal.expansion_ppm_per_k.alpha1"),
                        ("[station.thermal]\nreference_c = nan\n", "station.thermal.reference_c")):
        path.write_text(toml)
        with pytest.raises(ConfigError) as info:
            load_settings(path)
        assert f"'{field}'" in str(info.value) and "\n" not in str(info.value).strip()
