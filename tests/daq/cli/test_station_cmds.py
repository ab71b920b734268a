"""The station's system config, the operator's name, armcal ports and armcal --version."""

from __future__ import annotations

import pwd

import pytest

from calibrate.errors import InputError
from daq.board.ports import SerialPort, by_id_links, find_port, port_names, udev_rule
from daq.cli import armcal_version as package_version
from daq.cli import main
from daq.settings import default_operator, load_settings


def test_every_command_reads_the_system_config_unless_told_otherwise(tmp_path, monkeypatch):
    system = tmp_path / "etc-armcal.toml"
    system.write_text('[armcal]\nsocket = "/run/armcal/armcal.sock"\ndb = "/var/lib/armcal/armcal.sqlite"\n'
                      'port = "/dev/armcal-enc3"\nsettle_tolerance_counts = 2\n')
    for var in ("ARMCAL_DB", "ARMCAL_SOCKET", "ARMCAL_PORT", "ARMCAL_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("ARMCAL_SYSTEM_CONFIG", str(system))
    s = load_settings()
    assert (str(s.socket), str(s.db), s.port, s.settle_tolerance_counts) == (
        "/run/armcal/armcal.sock", "/var/lib/armcal/armcal.sqlite", "/dev/armcal-enc3", 2)
    own = tmp_path / "own.toml"
    own.write_text(f'[armcal]\nsocket = "{tmp_path}/s.sock"\n')
    assert load_settings(own).socket == tmp_path / "s.sock" and load_settings(own).port is None  # --config wins
    monkeypatch.setenv("ARMCAL_CONFIG", str(own))
    assert load_settings().socket == tmp_path / "s.sock"  # and so does $ARMCAL_CONFIG
    monkeypatch.delenv("ARMCAL_CONFIG")
    monkeypatch.setenv("ARMCAL_SYSTEM_CONFIG", str(tmp_path / "absent.toml"))
    assert load_settings().port is None  # no system config: the built-in defaults


def test_the_settle_settings_come_from_the_flags_of_serve_too(tmp_path, monkeypatch):
    s = load_settings(None, settle_s=0.5, settle_tolerance_counts=3)
    assert (s.settle_s, s.settle_tolerance_counts) == (0.5, 3)
    bad = tmp_path / "bad.toml"
    bad.write_text("[armcal]\nsettle_tolerance_counts = -1\n")
    with pytest.raises(Exception, match="settle_tolerance_counts"):
        load_settings(bad)


def test_the_operator_is_the_login_name_when_user_is_unset(monkeypatch):
    monkeypatch.setenv("USER", "ana")
    assert default_operator() == "ana"
    monkeypatch.delenv("USER")
    monkeypatch.delenv("LOGNAME", raising=False)
    import os

    assert default_operator() == pwd.getpwuid(os.getuid()).pw_name


def test_version_and_ports(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0 and capsys.readouterr().out.strip() == f"armcal {package_version()}"
    assert package_version()[0].isdigit()
    assert main(["ports"]) == 0
    out = capsys.readouterr().out
    assert out.strip()  # a list, or the sentence saying there is none
    assert main(["ports", "--udev", "/dev/no-such-board"]) == 2
    assert "no serial port '/dev/no-such-board'" in capsys.readouterr().err


def test_the_udev_line_names_the_board_by_vid_pid_and_serial():
    line = udev_rule(SerialPort("/dev/ttyACM0", vid_pid="2e8a:000a", serial_number="E66138935F4B2A28"))
    assert line == ('SUBSYSTEM=="tty", ATTRS{idVendor}=="2e8a", ATTRS{idProduct}=="000a", '
                    'ATTRS{serial}=="E66138935F4B2A28", SYMLINK+="armcal-enc3", GROUP="dialout", MODE="0660", '
                    'TAG+="systemd"')
    with pytest.raises(InputError, match="not a USB port"):
        udev_rule(SerialPort("/dev/ttyS0"))


def test_a_port_is_found_by_device_by_id_link_or_serial_number():
    board = SerialPort("/dev/ttyACM0", by_id="/dev/serial/by-id/usb-armcal_ENC3_E661-if00",
                       vid_pid="2e8a:000a", serial_number="E661")
    other = SerialPort("/dev/ttyS0")
    ports = [other, board]
    for name in ("/dev/ttyACM0", "/dev/serial/by-id/usb-armcal_ENC3_E661-if00", "E661"):
        assert find_port(ports, name) is board
    assert find_port(ports, "/dev/ttyUSB7") is None
    assert port_names(ports) == "/dev/ttyS0, /dev/serial/by-id/usb-armcal_ENC3_E661-if00"
    assert port_names([]) == "none"
    assert board.to_dict() == {"device": "/dev/ttyACM0", "by_id": "/dev/serial/by-id/usb-armcal_ENC3_E661-if00",
                               "vid_pid": "2e8a:000a", "serial_number": "E661", "description": None}


def test_by_id_links_name_the_device_each_link_resolves_to(tmp_path):
    (tmp_path / "ttyACM0").touch()
    (tmp_path / "by-id").mkdir()
    (tmp_path / "by-id" / "usb-armcal_ENC3_E661-if00").symlink_to(tmp_path / "ttyACM0")
    assert by_id_links(tmp_path / "by-id") == {
        str(tmp_path / "ttyACM0"): str(tmp_path / "by-id" / "usb-armcal_ENC3_E661-if00")}
    assert by_id_links(tmp_path / "missing") == {}
