#!/bin/sh
# Install the armcal systemd units (daemon, nightly recalibration + timer).
#
#   contrib/install.sh [--user] [--port PORT] [--run-as USER] [--web] [--armcal CMD] [--destdir DIR] [--dry-run] [--no-enable]
#
# System-wide (default, run with sudo): units go to /etc/systemd/system, the
# services run as --run-as USER (default: $SUDO_USER, else "armcal"; the user
# must exist and be in the dialout group) and group armcal (created here),
# the database is /var/lib/armcal/armcal.sqlite and the socket
# /run/armcal/armcal.sock. Both, and the board's port, go into the station
# config /etc/armcal/armcal.toml, which every armcal command reads, so
# `armcal status` finds the daemon. An existing config is kept (--port
# replaces its port line). The docs go to /usr/share/doc/armcal.
# Operators join the armcal group: sudo usermod -aG armcal NAME (then log in again).
#
# --port PORT    the board (best a /dev/serial/by-id/ path; `armcal ports` lists them)
# --web          also the web console (armcal-web.service, 127.0.0.1:8470); its URL
#                with the token is in /run/armcal-web/url ($XDG_RUNTIME_DIR/armcal-web/url)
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
# The udev rule contrib/udev/99-armcal.rules is an example to edit first
# (`armcal ports --udev PORT` prints the line for your board); it is not
# installed by this script.
set -eu

here=$(cd "$(dirname "$0")" && pwd)
mode=system
destdir=
dry=0
enable=1
web=0
run_as=${SUDO_USER:-armcal}
armcal=

port=
usage() { sed -n '2,32p' "$0" | sed 's/^# \{0,1\}//'; }

while [ $# -gt 0 ]; do
    case "$1" in
        --user) mode=user ;;
        --system) mode=system ;;
        --port) [ $# -ge 2 ] || { echo "install.sh: --port needs a device path" >&2; exit 2; }
                port=$2; shift ;;
        --run-as) [ $# -ge 2 ] || { echo "install.sh: --run-as needs a user name" >&2; exit 2; }
                  run_as=$2; shift ;;
        --destdir) [ $# -ge 2 ] || { echo "install.sh: --destdir needs a directory" >&2; exit 2; }
                   destdir=$2; enable=0; shift ;;
        --armcal) [ $# -ge 2 ] || { echo "install.sh: --armcal needs a command" >&2; exit 2; }
                  armcal=$2; shift ;;
        --dry-run) dry=1 ;;
        --web) web=1 ;;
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
    docdir=${XDG_DATA_HOME:-$HOME/.local/share}/doc/armcal
else
    unitdir=/etc/systemd/system
    systemctl="systemctl"
    db=/var/lib/armcal/armcal.sqlite
    sock=/run/armcal/armcal.sock
    confdir=/etc/armcal
    docdir=/usr/share/doc/armcal
fi
target="$destdir$unitdir"

# System units run as a service user with fixed paths; user units drop the
# lines a user manager cannot honour (User=, groups, system paths).
render() {
    if [ "$mode" = user ]; then
        sed -e "s|@ARMCAL@|$armcal|g" \
            -e '/^User=/d' -e '/^Group=/d' -e '/^SupplementaryGroups=/d' -e '/^Environment=ARMCAL_/d' \
            -e '/^EnvironmentFile=/d' -e '/^StateDirectory=/d' -e '/^ReadWritePaths=/d' \
            -e '/^ProtectSystem=/d' -e '/^ProtectHome=/d' -e '/^RuntimeDirectory/d' \
            -e "s|file:///usr/share/doc/armcal|file://$docdir|g" \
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
units="armcal.service armcal-nightly.service armcal-nightly.timer"
[ "$web" = 0 ] || units="$units armcal-web.service"
for unit in $units; do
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

if [ "$mode" = system ]; then
    # the armcal group: the service and the operators (socket and database)
    if [ -n "$destdir" ]; then
        echo "not creating the armcal group under --destdir (on the station: groupadd --system armcal)"
    elif getent group armcal >/dev/null 2>&1; then
        echo "group armcal exists"
    else
        run groupadd --system armcal
    fi
    if [ -z "$destdir" ] && id "$run_as" >/dev/null 2>&1; then
        run usermod -aG armcal "$run_as"
    fi

    # the station config every command reads
    conf="$destdir$confdir/armcal.toml"
    if [ "$dry" = 1 ]; then
        echo "would write $conf (port ${port:-unset}, socket $sock, db $db) unless it exists"
    elif [ -f "$conf" ]; then
        if [ -n "$port" ]; then
            tmp="$conf.tmp"
            if grep -q '^port *=' "$conf"; then
                sed "s|^port *=.*|port = \"$port\"|" "$conf" > "$tmp"
            else
                sed "s|^\[armcal\]|[armcal]\nport = \"$port\"|" "$conf" > "$tmp"
            fi
            mv "$tmp" "$conf"
            echo "kept $conf, port set to $port"
        else
            echo "kept $conf"
        fi
    else
        mkdir -p "$destdir$confdir"
        tmp="$conf.tmp"
        {
            echo "# The armcal station: read by every armcal command when neither --config nor"
            echo "# \$ARMCAL_CONFIG is given. Written by contrib/install.sh; edit freely."
            echo "[armcal]"
            if [ -n "$port" ]; then
                echo "port = \"$port\""
            else
                echo "# port = \"/dev/serial/by-id/usb-...\"   # the board: see 'armcal ports'"
            fi
            echo "socket = \"$sock\""
            echo "db = \"$db\""
            echo "# settle_s = 0.3                 # seconds the arm must be still for a capture"
            echo "# settle_tolerance_counts = 1    # largest count spread inside that window"
            echo ""
            echo "# [station.arm] / [station.plate] / [station.encoders]: see the calibration guide"
            echo "# what the certificate names (docs/verification.md, 'The certificate'):"
            echo "# [station.identity]      lab, arm_model, arm_serial, calibration_interval_days = 365"
            echo "# [station.plate]         id, certificate (hole_tolerance_m = 10e-6)"
            echo "# [station.gauge_blocks]  id, certificate, tolerance_m = 2e-6"
            echo "# [station.environment]   temperature_c, allowed_temperature_c = [18, 22]"
            echo "# [verification]          mpe_source = \"manufacturer\", mpe_reference = \"...\""
            echo ""
            echo "[nightly]"
            echo "promote = \"auto\"    # \"release\": the nightly job leaves each calibration for a person (armcal release)"
            echo "certificates_dir = \"$(dirname "$db")/certificates\"   # each run's verification and certificate"
        } > "$tmp"
        chmod 0644 "$tmp"
        mv "$tmp" "$conf"
        echo "installed $conf"
    fi
    [ -n "$port" ] || echo "no --port given: set 'port' in $confdir/armcal.toml ('armcal ports' lists the boards); the daemon does not start without it"

    echo "operators: sudo usermod -aG armcal NAME, then they log in again; check with: armcal status"
fi

# the docs the units' Documentation= names
if [ "$dry" = 1 ]; then
    echo "would copy the docs to $destdir$docdir"
else
    mkdir -p "$destdir$docdir"
    for doc in "$here"/../docs/*.md; do
        cp "$doc" "$destdir$docdir/" && chmod 0644 "$destdir$docdir/$(basename "$doc")"
    done
    echo "installed the docs in $destdir$docdir"
fi

if [ "$enable" = 1 ]; then
    run $systemctl daemon-reload
    run $systemctl enable --now armcal.service
    run $systemctl enable --now armcal-nightly.timer
    [ "$web" = 0 ] || run $systemctl enable --now armcal-web.service
    if [ "$mode" = user ]; then journal="journalctl --user-unit"; else journal="journalctl -u"; fi
    echo "check with: $systemctl list-timers armcal-nightly.timer; $journal armcal-nightly"
else
    echo "not enabled; to start: $systemctl daemon-reload && $systemctl enable --now armcal.service armcal-nightly.timer"
fi
