"""Every number on every command is ASCII-only, every setting has a physical range, big inputs are bounded."""

from __future__ import annotations

import argparse

import pytest

from calibrate.errors import ConfigError
from daq.cli import build_parser, main
from daq.settings import load_settings

UNICODE_NUMBERS = ("٣", "1_2", "٠.٥", "３", "٤٠")


def _actions(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _actions(sub, (*path, name))
        else:
            yield path, action


def test_every_typed_option_of_every_command_refuses_unicode_digits():
    numeric = 0
    for path, action in _actions(build_parser()):
        if action.type is None:
            continue
        assert action.type not in (int, float), (path, action.option_strings or action.dest)
        try:
            reads_numbers = isinstance(action.type("12"), int | float)
        except (argparse.ArgumentTypeError, ValueError):
            reads_numbers = True  # a number with bounds 12 is outside of (a seed, a temperature, ...)
        if not reads_numbers:
            continue  # a name or a path: any text is its own
        for text in UNICODE_NUMBERS:
            with pytest.raises((argparse.ArgumentTypeError, ValueError)):
                action.type(text)
        numeric += 1
    assert numeric >= 20  # the walk reached the commands


@pytest.mark.parametrize("argv", [
    ["plan", "--n", "٣"], ["plan", "--n", "1_2"],
    ["serve", "--settle-timeout", "٣"], ["serve", "--settle-tolerance", "٠"], ["serve", "--settle-window", "٠.٥"],
    ["calibrate", "--seed", "-1"], ["calibrate", "--seed", str(2**63)], ["compare", "--seed", "9" * 5000],
    ["sim", "--pose", "C7", "٤٠", "up"],
])
def test_bad_numbers_are_one_line_and_exit_2(argv, capsys, tmp_path):
    try:
        code = main([*argv, "--db", str(tmp_path / "x.sqlite")] if argv[0] in ("plan", "calibrate", "compare")
                    else argv)
    except SystemExit as stop:  # argparse's usage error
        code = stop.code
    err = capsys.readouterr().err
    assert code == 2 if argv[0] != "sim" else code != 0
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err


ABSURD = [
    ("[armcal]\nsettle_s = 1e308\n", "settle_s", "0 < settle_s <= 10"),
    ("[armcal]\nbaud = 9600\n", "baud", "115200"),
    ("[armcal]\nrate_hz = 100000\n", "rate_hz", "1 <= rate_hz <= 5555"),
    ("[armcal]\nclient_idle_timeout_s = 1e300\n", "client_idle_timeout_s", "<= 86400"),
    ("[station.calibration]\ntip_sigma_m = 1e308\n", "tip_sigma_m", "0 <= tip_sigma_m <= 0.001"),
    ("[station.calibration.tolerances]\na0_m = 1e-308\n", "tolerances.a0_m", "1e-06 <= a0_m <= 0.1"),
    ("[station.calibration.tolerances]\nzero1_deg = 1e-300\n", "zero1_deg", "0.0001 <= zero1_deg <= 180"),
    ("[station.encoders]\ncounts_per_turn = 4096\n", "counts_per_turn", "1024 <= counts_per_turn <= 1024"),
    ("[station.arm]\na2_m = 1e300\n", "a2_m", "-2 <= a2_m <= 2"),
    ("[station.plate]\npitch_m = 5.0\n", "pitch_m", "<= 0.2"),
]


@pytest.mark.parametrize("toml, key, allowed", ABSURD)
def test_an_absurd_setting_is_one_line_naming_the_key_and_its_range(toml, key, allowed, tmp_path):
    cfg = tmp_path / "armcal.toml"
    cfg.write_text(toml)
    with pytest.raises(ConfigError) as err:
        load_settings(cfg)
    text = str(err.value)
    assert key in text and "\n" not in text
    assert allowed in text, text


def test_configs_too_big_or_too_deep_or_not_files_are_one_line(tmp_path):
    deep = tmp_path / "deep.toml"
    deep.write_text("[armcal]\nx = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ConfigError, match="nests arrays or tables too deeply"):
        load_settings(deep)
    with pytest.raises(ConfigError, match="not a regular file"):
        load_settings("/dev/zero")
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * (2 << 20) + "\n")
    with pytest.raises(ConfigError, match="a station's configuration is at most"):
        load_settings(big)


def test_import_of_a_device_or_an_endless_line_is_one_line(tmp_path, capsys):
    db = str(tmp_path / "x.sqlite")
    assert main(["import", "/dev/zero", "--db", db]) == 2
    assert "is a device, not a CSV file" in capsys.readouterr().err
    long = tmp_path / "long.csv"
    long.write_text("count1,count2,count3,hole,height_mm\n" + "1" * 200_000 + "\n")
    assert main(["import", str(long), "--db", db]) == 2
    err = capsys.readouterr().err
    assert "line 2: longer than" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("argv, words", [
    (["sim", "--pose", "A1", "40", "sideways"], "--pose elbow must be up or down, not 'sideways'"),
    (["sim", "--first-seq", "70000"], "first_seq must be 0..65535"),
    (["check", "--by", "a\x1b[31mb"], "argument --by: 'a\\x1b[31mb' is not a person's name"),
    (["exclude", "1", "--by", " "], "argument --by: ' ' is not a person's name"),
    (["check", "--by", "x" * 65], "is not a person's name (1 to 64 printable characters)"),
])
def test_a_refused_sim_or_name_is_one_line_and_leaves_nothing_behind(argv, words, capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # where armcal sim would make its control folder
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", None)
    db = [] if argv[0] == "sim" else ["--db", str(tmp_path / "x.sqlite")]
    try:
        code = main([*argv, *db])
    except SystemExit as stop:  # argparse's usage error
        code = stop.code
    err = capsys.readouterr().err
    assert code == 2 and words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert list(tmp_path.iterdir()) == []  # no control folder, no database


def test_a_database_that_is_a_dangling_link_is_one_line(tmp_path, capsys):
    link = tmp_path / "station.sqlite"
    link.symlink_to(tmp_path / "gone" / "station.sqlite")
    rows = tmp_path / "poses.csv"
    rows.write_text("hole,height_mm,elbow,count1,count2,count3\nC7,0,up,1,2,3\n")
    code = main(["import", "--db", str(link), str(rows)])
    err = capsys.readouterr().err
    assert code == 4 and "is a symbolic link to" in err and "which does not exist" in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "gone").exists()
