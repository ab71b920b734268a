"""contrib/install.sh --web: the console as a systemd unit beside the daemon."""

from __future__ import annotations

import subprocess
import sys

import pytest
from support import REPO


@pytest.mark.timeout(60)
@pytest.mark.parametrize("mode", ["system", "user"])
def test_install_web_puts_the_console_unit_beside_the_daemon(tmp_path, mode):
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path / "home"), "PYTHON": sys.executable}
    how = ["--user"] if mode == "user" else ["--run-as", "armcal"]
    # --armcal: the units run this checkout's interpreter (building the station's environment is
    # the install test's, tests/daq/nightly/test_nightly_cmds.py)
    script = ["sh", str(REPO / "contrib" / "install.sh"), *how, "--armcal", f"{sys.executable} -m daq"]
    run = subprocess.run([*script, "--destdir", str(tmp_path / "root"), "--web"], capture_output=True, text=True,
                         env=env, timeout=30)
    assert run.returncode == 0, run.stderr
    unit_dir = tmp_path / "root" / ("etc/systemd/system" if mode == "system" else
                                    str(tmp_path / "home" / ".config/systemd/user").lstrip("/"))
    units = {p.name: p.read_text() for p in unit_dir.iterdir()}
    assert {"armcal.service", "armcal-web.service"} <= set(units)
    web = units["armcal-web.service"]
    assert "@" not in web.replace("@ARMCAL", "")
    assert f"ExecStart={sys.executable} -m daq web --url-file %t/armcal-web/url" in web
    assert "Wants=armcal.service" in web and "After=armcal.service" in web
    if mode == "system":
        assert "User=armcal" in web and "Group=armcal" in web and "RuntimeDirectory=armcal-web" in web
    else:
        assert "User=" not in web and "WantedBy=default.target" in web
    # without --web, no console unit
    bare = subprocess.run([*script, "--destdir", str(tmp_path / "bare")], capture_output=True, text=True,
                          env=env, timeout=30)
    assert bare.returncode == 0, bare.stderr
    assert not list((tmp_path / "bare").rglob("armcal-web.service"))
