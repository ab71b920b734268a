"""contrib/install.sh: the station's own environment under /opt/armcal, its units and config.

In a file of its own: building an environment with pip is the suite's longest single
test, and runs beside the others.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from support import REPO


def _install_env(tmp_path) -> dict[str, str]:
    """A plain environment for install.sh: no venv on PATH, the station's pip settings kept."""
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path / "home"), "PYTHON": sys.executable}
    env.update({k: v for k, v in os.environ.items() if k.startswith("PIP_")})
    env.setdefault("PIP_CACHE_DIR", os.path.expanduser("~/.cache/pip"))  # wheels already fetched are reused
    # the environment's byte-code is compiled as the interpreter first imports each module; what
    # is tested is where install.sh builds, links and points the units, not pip's compileall.
    # pip reads PIP_NO_COMPILE as the value of its "compile" switch: "0" is --no-compile ("1"
    # would compile every module installed, some 15 CPU-seconds here)
    env["PIP_NO_COMPILE"] = "0"
    return env


@pytest.mark.slow(cpu_s=22)  # this file: the suite's longest, started first
@pytest.mark.timeout(900)
def test_install_script_builds_its_own_environment_into_a_destdir(tmp_path, monkeypatch):
    """A system install under DESTDIR: a versioned venv with armcal copied in (not editable),
    the venv link, and units that run it."""
    script = REPO / "contrib" / "install.sh"
    root = tmp_path / "root"
    args = ["sh", str(script), "--destdir", str(root), "--create-user", "armcal",
            "--port", "/dev/serial/by-id/usb-ENC3_1-if00"]
    run = subprocess.run(args, capture_output=True, text=True, env=_install_env(tmp_path), timeout=880)
    assert run.returncode == 0, run.stderr + run.stdout
    # the environment: /opt/armcal/<version>, and /opt/armcal/venv -> it
    link = root / "opt/armcal/venv"
    assert link.is_symlink() and "/" not in os.readlink(link)
    envdir = root / "opt/armcal" / os.readlink(link)
    assert os.readlink(link).startswith("0.1.0")  # the checkout's version (and commit)
    py = envdir / "bin/python"
    probe = subprocess.run([str(py), "-c", "import daq, sys; print(daq.__file__); print(sys.prefix)"],
                           capture_output=True, text=True, timeout=60, cwd=tmp_path)  # not beside the checkout
    assert probe.returncode == 0, probe.stderr
    where, prefix = probe.stdout.split()
    assert Path(prefix).resolve() == envdir.resolve()  # its own environment, not the one running the tests
    assert where.startswith(str(envdir)) and "site-packages" in where  # a copy, not the checkout
    assert str(REPO) not in where
    assert not list(envdir.glob("lib/python*/site-packages/__editable__*"))
    # built under DESTDIR, named for where it runs: scripts and config say /opt/armcal/<version>
    exe = (envdir / "bin/armcal").read_text().splitlines()[0]
    assert exe == f"#!/opt/armcal/{envdir.name}/bin/python"
    assert str(root) not in (envdir / "pyvenv.cfg").read_text()
    # the units run that environment's armcal
    units = {p.name: p.read_text() for p in (root / "etc/systemd/system").iterdir()}
    assert set(units) == {"armcal.service", "armcal-nightly.service", "armcal-nightly.timer"}
    for text in units.values():
        assert "@" not in text  # every placeholder filled in
    assert "ExecStart=/opt/armcal/venv/bin/armcal serve" in units["armcal.service"]
    assert "ExecStart=/opt/armcal/venv/bin/armcal calibrate" in units["armcal-nightly.service"]
    assert "User=armcal" in units["armcal.service"] and "SupplementaryGroups=dialout" in units["armcal.service"]
    assert "Group=armcal" in units["armcal.service"] and "Group=armcal" in units["armcal-nightly.service"]
    assert "RestartPreventExitStatus=78" in units["armcal.service"] and "WatchdogSec=" in units["armcal.service"]
    assert "Persistent=true" in units["armcal-nightly.timer"]
    # the operators' command is the same environment
    assert os.readlink(root / "usr/local/bin/armcal") == "/opt/armcal/venv/bin/armcal"
    # the service user is not created under DESTDIR: the script says how, with both groups
    assert "--groups dialout,armcal armcal" in run.stdout
    # one station config, read by the daemon, the nightly job and every client alike
    conf = root / "etc/armcal/armcal.toml"
    from daq.settings import load_settings

    monkeypatch.setenv("ARMCAL_SYSTEM_CONFIG", str(conf))
    for var in ("ARMCAL_DB", "ARMCAL_SOCKET", "ARMCAL_PORT", "ARMCAL_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    got = load_settings()
    assert str(got.socket) == "/run/armcal/armcal.sock" and str(got.db) == "/var/lib/armcal/armcal.sqlite"
    assert got.port == "/dev/serial/by-id/usb-ENC3_1-if00"
    # the nightly job leaves its certificates beside the database, where its unit may write
    assert got.nightly.promote == "release" and str(got.nightly.certificates_dir) == "/var/lib/armcal/certificates"
    assert "ReadWritePaths=-/var/lib/armcal" in units["armcal-nightly.service"]
    assert "RuntimeDirectory=armcal" in units["armcal.service"]  # /run/armcal/, as the config says
    assert "operators: sudo usermod -aG armcal NAME" in run.stdout
    # Documentation= names files the install put there
    for text in units.values():
        docs = [line.split("file://", 1)[1] for line in text.splitlines() if line.startswith("Documentation=")]
        assert docs and all((root / d.lstrip("/")).is_file() for d in docs), docs
    assert "not enabled" in run.stdout  # a destdir install never touches systemctl
    # the environment runs on its own: its armcal answers, from its own copy
    version = subprocess.run([str(envdir / "bin/python"), "-m", "daq", "--version"], capture_output=True,
                             text=True, timeout=60, cwd=tmp_path)
    assert version.returncode == 0 and version.stdout.startswith("armcal 0.1.0"), version.stderr


@pytest.mark.timeout(60)
def test_install_script_user_units_with_a_given_command(tmp_path):
    """--user with --armcal CMD (a development checkout): user units, no environment built."""
    script = REPO / "contrib" / "install.sh"
    root = tmp_path / "root"
    cmd = f"{sys.executable} -m daq"
    run = subprocess.run(["sh", str(script), "--destdir", str(root), "--user", "--armcal", cmd],
                         capture_output=True, text=True, env=_install_env(tmp_path), timeout=30)
    assert run.returncode == 0, run.stderr
    unit_dir = root / str(tmp_path / "home" / ".config/systemd/user").lstrip("/")
    units = {p.name: p.read_text() for p in unit_dir.iterdir()}
    assert set(units) == {"armcal.service", "armcal-nightly.service", "armcal-nightly.timer"}
    for text in units.values():
        assert "@" not in text
    assert f"ExecStart={cmd} serve" in units["armcal.service"]
    # the promotion mode (auto or release) and the certificates folder come from the [nightly] table
    (start,) = [ln for ln in units["armcal-nightly.service"].splitlines() if ln.startswith("ExecStart=")]
    assert start == f"ExecStart={cmd} calibrate --json"
    assert "User=" not in units["armcal.service"] and "WantedBy=default.target" in units["armcal.service"]
    assert not (root / str(tmp_path / "home" / ".local/share/armcal").lstrip("/")).exists()  # nothing built
    assert "not enabled" in run.stdout


def test_install_script_dry_run_changes_nothing(tmp_path):
    script = REPO / "contrib" / "install.sh"
    env = _install_env(tmp_path)
    env["HOME"] = str(tmp_path)
    run = subprocess.run(["sh", str(script), "--user", "--dry-run"], capture_output=True, text=True,
                         env=env, timeout=30)
    assert run.returncode == 0, run.stderr
    assert "would build the environment" in run.stdout and "/.local/share/armcal/0.1.0" in run.stdout
    assert "would run: systemctl --user enable armcal.service armcal-nightly.timer" in run.stdout
    assert list(tmp_path.iterdir()) == []
    bad = subprocess.run(["sh", str(script), "--bogus"], capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "unknown option --bogus" in bad.stderr
    bad = subprocess.run(["sh", str(script), "--prefix", "relative/dir", "--dry-run"], capture_output=True,
                         text=True, timeout=30)
    assert bad.returncode == 2 and "absolute path" in bad.stderr


@pytest.mark.timeout(60)
@pytest.mark.parametrize("mode", ["system", "user"])
def test_install_web_puts_the_console_unit_beside_the_daemon(tmp_path, mode):
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path / "home"), "PYTHON": sys.executable}
    how = ["--user"] if mode == "user" else ["--run-as", "armcal"]
    # --armcal: the units run this checkout's interpreter (building the station's environment is
    # the test above's)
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


_FAKE_PYTHON = """#!/bin/sh
# An interpreter for install.sh that builds environments in no time: -c runs the real one;
# -m venv DIR makes DIR/bin/python, whose pip fails as FAKE_PIP says and whose imports succeed.
if [ "$1" = -m ] && [ "$2" = venv ]; then
    mkdir -p "$3/bin" && printf '%s\\n' "#!/bin/sh" \\
        "if [ \\"\\$2\\" = pip ]; then" \\
        "  [ -z \\"\\$FAKE_PIP\\" ] || { echo 'ERROR: No matching distribution found' >&2; exit 1; }" \\
        "  echo built > \\"$3/built\\"; fi" > "$3/bin/python" && chmod +x "$3/bin/python"
    exit 0
fi
exec REAL "$@"
"""


@pytest.mark.timeout(60)
def test_a_rerun_builds_beside_the_environment_in_service_and_a_failed_one_leaves_it_there(tmp_path, monkeypatch):
    fake = tmp_path / "python3"
    fake.write_text(_FAKE_PYTHON.replace("REAL", sys.executable))
    fake.chmod(0o755)
    env = {**_install_env(tmp_path), "PYTHON": str(fake)}
    root, opt = tmp_path / "root", tmp_path / "root/opt/armcal"
    args = ["sh", str(REPO / "contrib" / "install.sh"), "--destdir", str(root), "--run-as", "armcal"]

    def install(**extra: str) -> subprocess.CompletedProcess:
        return subprocess.run(args, capture_output=True, text=True, env={**env, **extra}, timeout=30)

    first = install()
    assert first.returncode == 0, first.stderr
    name = os.readlink(opt / "venv")
    assert (opt / name / "built").is_file()
    # the udev rule of the board (MicroPython's RP2040), installed; one edited for a board is kept
    rule = root / "etc/udev/rules.d/99-armcal-rp2040.rules"
    assert rule.read_text() == (REPO / "contrib/udev/99-armcal-rp2040.rules").read_text()
    assert 'ATTRS{idVendor}=="2e8a", ATTRS{idProduct}=="0005"' in rule.read_text()
    rule.write_text(rule.read_text() + '# edited: ATTRS{serial}=="e6614c31"\n')
    again = install()  # the same version: built beside, the link moved in one rename, the old one kept
    assert again.returncode == 0, again.stderr
    assert os.readlink(opt / "venv") == f"{name}.2" and (opt / name / "built").is_file()
    assert f"(was {name}, kept)" in again.stdout
    assert "kept " + str(rule) in again.stdout and "edited" in rule.read_text()
    offline = install(FAKE_PIP="1")  # pip cannot fetch: the environment in service stays, and is said to
    assert offline.returncode == 1
    assert os.readlink(opt / "venv") == f"{name}.2" and (opt / f"{name}.2" / "built").is_file()
    assert not (opt / f"{name}.3").exists()  # what the failed run began is gone, and only that
    said = offline.stderr.strip().splitlines()[-1]  # after pip's own words, install.sh's one line
    assert said.startswith("install.sh: pip install") and "no network" in said
    assert said.endswith(f"the running version is unchanged: {opt}/venv -> {name}.2")
    # the config: a person releases each calibration, and it says what to fill in
    conf = root / "etc/armcal/armcal.toml"
    text = conf.read_text()
    assert "FILL IN" in text and "[station.identity]      lab, arm_model, arm_serial" in text
    assert "# port = " in text and "FILL IN: the board" in text  # no --port given
    assert "fill in what /etc/armcal/armcal.toml marks FILL IN" in first.stdout
    assert "fill in what" not in again.stdout  # the config was kept, not written
    from daq.settings import load_settings

    monkeypatch.setenv("ARMCAL_SYSTEM_CONFIG", str(conf))
    for var in ("ARMCAL_DB", "ARMCAL_SOCKET", "ARMCAL_PORT", "ARMCAL_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    assert load_settings().nightly.promote == "release"
