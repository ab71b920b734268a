#!/bin/sh
# Install the armcal systemd units (daemon, nightly recalibration + timer).
#
#   contrib/install.sh [--user] [--run-as USER] [--armcal CMD] [--destdir DIR] [--dry-run] [--no-enable]
#
# System-wide (default, run with sudo): units go to /etc/systemd/system, the
# services run as --run-as USER (default: $SUDO_USER, else "armcal"; the user
# must exist and be in the dialout group), the database is
# /var/lib/armcal/armcal.sqlite and the socket /run/armcal/armcal.sock.
#
# Per user (--user, no root needed): units go to ~/.config/systemd/user
# (or $XDG_CONFIG_HOME/systemd/user), the database and socket are armcal's
# defaults in your home and runtime directory. For the timer to fire while
# you are logged out: loginctl enable-linger $USER.
#
# --destdir DIR  install under DIR (packaging, tests); implies --no-enable
# --armcal CMD   how the units start armcal (default: "PYTHON -m daq" with the
#                interpreter armcal is installed in; PYTHON defaults to python3)
# --dry-run      print what would be done, change nothing
# --no-enable    copy the units but do not run systemctl
#
# The udev rule contrib/udev/99-armcal.rules is an example to edit first;
# it is not installed by this script.
set -eu

here=$(cd "$(dirname "$0")" && pwd)
mode=system
destdir=
dry=0
enable=1
run_as=${SUDO_USER:-armcal}
armcal=

usage() { sed -n '2,23p' "$0" | sed 's/^# \{0,1\}//'; }

while [ $# -gt 0 ]; do
    case "$1" in
        --user) mode=user ;;
        --system) mode=system ;;
        --run-as) [ $# -ge 2 ] || { echo "install.sh: --run-as needs a user name" >&2; exit 2; }
                  run_as=$2; shift ;;
        --destdir) [ $# -ge 2 ] || { echo "install.sh: --destdir needs a directory" >&2; exit 2; }
                   destdir=$2; enable=0; shift ;;
        --armcal) [ $# -ge 2 ] || { echo "install.sh: --armcal needs a command" >&2; exit 2; }
                  armcal=$2; shift ;;
        --dry-run) dry=1 ;;
        --no-enable) enable=0 ;;
        -h|--help) usage; exit 0 ;;
        *) echo "install.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done

# The units start armcal through the interpreter it is installed in
# (python -m daq), not through whatever `armcal` on PATH is: a pyenv shim or
# an activated venv's PATH is not there for a service.
if [ -z "$armcal" ]; then
    py=${PYTHON:-python3}
    exe=$("$py" -c 'import daq, sys; print(sys.executable)' 2>/dev/null || true)
    if [ -z "$exe" ]; then
        echo "install.sh: armcal is not installed for $py; install it first (pip install .), or give --armcal CMD" >&2
        exit 1
    fi
    armcal="$exe -m daq"
fi

if [ "$mode" = user ]; then
    unitdir=${XDG_CONFIG_HOME:-$HOME/.config}/systemd/user
    systemctl="systemctl --user"
else
    unitdir=/etc/systemd/system
    systemctl="systemctl"
    db=/var/lib/armcal/armcal.sqlite
    sock=/run/armcal/armcal.sock
fi
target="$destdir$unitdir"

# System units run as a service user with fixed paths; user units drop the
# lines a user manager cannot honour (User=, groups, system paths).
render() {
    if [ "$mode" = user ]; then
        sed -e "s|@ARMCAL@|$armcal|g" \
            -e '/^User=/d' -e '/^SupplementaryGroups=/d' -e '/^Environment=ARMCAL_/d' \
            -e '/^EnvironmentFile=/d' -e '/^StateDirectory=/d' -e '/^ReadWritePaths=/d' \
            -e '/^ProtectSystem=/d' -e '/^ProtectHome=/d' -e '/^RuntimeDirectory/d' \
            -e 's|^WantedBy=multi-user.target|WantedBy=default.target|' "$1"
    else
        sed -e "s|@ARMCAL@|$armcal|g" -e "s|@USER@|$run_as|g" \
            -e "s|@DB@|$db|g" -e "s|@SOCKET@|$sock|g" "$1"
    fi
}

run() {
    if [ "$dry" = 1 ]; then echo "would run: $*"; else "$@"; fi
}

if [ "$dry" = 1 ]; then
    echo "would install into $target ($mode units, armcal at $armcal)"
else
    mkdir -p "$target"
fi
for unit in armcal.service armcal-nightly.service armcal-nightly.timer; do
    if [ "$dry" = 1 ]; then
        echo "would write $target/$unit"
    else
        tmp="$target/.$unit.tmp"
        render "$here/systemd/$unit" > "$tmp"
        chmod 0644 "$tmp"
        mv "$tmp" "$target/$unit"
        echo "installed $target/$unit"
    fi
done

if [ "$enable" = 1 ]; then
    run $systemctl daemon-reload
    run $systemctl enable --now armcal.service
    run $systemctl enable --now armcal-nightly.timer
    if [ "$mode" = user ]; then journal="journalctl --user-unit"; else journal="journalctl -u"; fi
    echo "check with: $systemctl list-timers armcal-nightly.timer; $journal armcal-nightly"
else
    echo "not enabled; to start: $systemctl daemon-reload && $systemctl enable --now armcal.service armcal-nightly.timer"
fi
