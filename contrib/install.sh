#!/bin/sh
# Install armcal as a station runs it: its own virtual environment, the systemd
# units (daemon, nightly recalibration + timer) and the station config.
#
#   contrib/install.sh [--user] [--prefix DIR] [--port PORT] [--run-as USER] [--create-user USER] [--web]
#                      [--armcal CMD] [--destdir DIR] [--dry-run] [--no-enable]
#
# The software: a virtual environment of its own, PREFIX/VERSION (VERSION is
# the checkout's version and commit, e.g. 0.1.0-9b03ea8), with armcal
# installed into it from this checkout by `pip install .` (a copy, not an
# editable install: a later `git pull` does not change what runs), and the
# link PREFIX/venv pointing at it. The units run PREFIX/venv/bin/armcal. An
# upgrade builds the next version beside the others and moves the link in one
# rename; the same version again is built beside the one in service, as
# VERSION.2, VERSION.3, ...: the environment in service is never removed, and
# a build that fails (pip cannot fetch, ...) leaves it running and in place.
# A rollback moves the link back (docs/operator-guide.md, "Upgrade and roll back").
#
# System-wide (default, run with sudo): PREFIX is /opt/armcal, the units go to
# /etc/systemd/system, the services run as --run-as USER (default: $SUDO_USER,
# else "armcal"; the user must exist and be in the dialout group) and group
# armcal (created here), the database is /var/lib/armcal/armcal.sqlite and the
# socket /run/armcal/armcal.sock. Both, and the board's port, go into the
# station config /etc/armcal/armcal.toml, which every armcal command reads, so
# `armcal status` finds the daemon. An existing config is kept (--port
# replaces its port line). The docs go to /usr/share/doc/armcal.
# Operators join the armcal group: sudo usermod -aG armcal NAME (then log in again).
#
# --prefix DIR        where the versioned environments and the venv link go
#                     (default /opt/armcal; --user: ~/.local/share/armcal)
# --port PORT         the board (best a /dev/serial/by-id/ path; `armcal ports` lists them)
# --create-user USER  create the service user USER (a system user, no login, in
#                     the groups dialout and armcal; an existing one is added to
#                     them) and run the services as USER
# --web               also the web console (armcal-web.service, 127.0.0.1:8470); its URL
#                     with the token is in /run/armcal-web/url ($XDG_RUNTIME_DIR/armcal-web/url)
#                     (mode 0600, the service user's); each operator gets a token of their
#                     own: sudo -u USER armcal web grant LOGIN [--release]
# Per user (--user, no root needed): units go to ~/.config/systemd/user
# (or $XDG_CONFIG_HOME/systemd/user), the database and socket are armcal's
# defaults in your home and runtime directory. For the timer to fire while
# you are logged out: loginctl enable-linger $USER.
#
# --destdir DIR  install under DIR (packaging, tests); implies --no-enable; the
#                environment is built there but names PREFIX, where it will run
# --armcal CMD   run the units with CMD instead of building an environment (a
#                development checkout; CMD is e.g. "/path/to/python -m daq")
# --dry-run      print what would be done, change nothing
# --no-enable    install but do not run systemctl
#
# The interpreter of the environment is $PYTHON (default python3, 3.11 or newer).
# A system install also installs the udev rule of the ENC3 board of
# docs/hardware.md (a MicroPython RP2040, USB id 2E8A:0005: /dev/armcal-enc3
# for the dialout group) as /etc/udev/rules.d/99-armcal-rp2040.rules; one
# already there that differs (edited for a board's serial) is kept. For another
# board, contrib/udev/99-armcal.rules is an example to edit
# (`armcal ports --udev PORT` prints the line for your board).
set -eu
umask 022

here=$(cd "$(dirname "$0")" && pwd)
src=$(cd "$here/.." && pwd)
mode=system
destdir=
dry=0
enable=1
web=0
run_as=${SUDO_USER:-armcal}
create_user=
armcal=
prefix=
port=
wrote_conf=0
usage() { sed -n '2,55p' "$0" | sed 's/^# \{0,1\}//'; }

while [ $# -gt 0 ]; do
    case "$1" in
        --user) mode=user ;;
        --system) mode=system ;;
        --port) [ $# -ge 2 ] || { echo "install.sh: --port needs a device path" >&2; exit 2; }
                port=$2; shift ;;
        --run-as) [ $# -ge 2 ] || { echo "install.sh: --run-as needs a user name" >&2; exit 2; }
                  run_as=$2; shift ;;
        --create-user) [ $# -ge 2 ] || { echo "install.sh: --create-user needs a user name" >&2; exit 2; }
                       create_user=$2; run_as=$2; shift ;;
        --prefix) [ $# -ge 2 ] || { echo "install.sh: --prefix needs a directory" >&2; exit 2; }
                  prefix=$2; shift ;;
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

case "$create_user" in
    ''|[a-z_]*) ;;
    *) echo "install.sh: --create-user $create_user: not a user name" >&2; exit 2 ;;
esac
if [ -n "$create_user" ] && [ "$mode" = user ]; then
    echo "install.sh: --create-user is for a system install (a --user install runs as you)" >&2; exit 2
fi

if [ "$mode" = user ]; then
    unitdir=${XDG_CONFIG_HOME:-$HOME/.config}/systemd/user
    systemctl="systemctl --user"
    docdir=${XDG_DATA_HOME:-$HOME/.local/share}/doc/armcal
    prefix=${prefix:-${XDG_DATA_HOME:-$HOME/.local/share}/armcal}
else
    unitdir=/etc/systemd/system
    systemctl="systemctl"
    db=/var/lib/armcal/armcal.sqlite
    sock=/run/armcal/armcal.sock
    confdir=/etc/armcal
    docdir=/usr/share/doc/armcal
    prefix=${prefix:-/opt/armcal}
fi
case "$prefix" in
    /*) ;;
    *) echo "install.sh: --prefix $prefix: give an absolute path" >&2; exit 2 ;;
esac
target="$destdir$unitdir"

run() {
    if [ "$dry" = 1 ]; then echo "would run: $*"; else "$@"; fi
}

# ------------------------------------------------------------- the software
# PREFIX/VERSION is a virtual environment with armcal installed from this
# checkout (not editable); PREFIX/venv is the link the units run through.
if [ -z "$armcal" ]; then
    py=${PYTHON:-python3}
    if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
        echo "install.sh: $py is not Python 3.11 or newer; give PYTHON=/path/to/python3.11" >&2
        exit 1
    fi
    version=$("$py" -c 'import sys, tomllib; print(tomllib.load(open(sys.argv[1], "rb"))["project"]["version"])' \
              "$src/pyproject.toml")
    commit=$(git -C "$src" rev-parse --short HEAD 2>/dev/null || true)
    name=$version${commit:+-$commit}
    armcal="$prefix/venv/bin/armcal"
    # the environment in service (the one the link names), if any: never removed nor rebuilt in place
    live=$(readlink "$destdir$prefix/venv" 2>/dev/null || true)
    # the same version again is built beside it, as NAME.2, NAME.3, ... (a venv cannot be moved once built)
    build=$name
    n=1
    while [ -e "$destdir$prefix/$build" ] || [ -L "$destdir$prefix/$build" ]; do
        n=$((n + 1)); build=$name.$n
    done
    envdir="$prefix/$build"
    if [ -n "$live" ]; then unchanged="the running version is unchanged: $destdir$prefix/venv -> $live"
    else unchanged="nothing was installed before, and nothing is now"; fi
    if [ "$dry" = 1 ]; then
        echo "would build the environment $destdir$envdir ($py -m venv; pip install $src) beside the others" \
             "and point $destdir$prefix/venv at it${live:+ (now -> $live, kept)}"
    else
        mkdir -p "$destdir$prefix"
        echo "building $destdir$envdir (pip install $src; this takes a minute or two)"
        fail() {
            echo "install.sh: $1; $unchanged" >&2
            rm -rf "$destdir$envdir"  # only the one this run began
            exit 1
        }
        "$py" -m venv "$destdir$envdir" || fail "$py -m venv $destdir$envdir failed"
        "$destdir$envdir/bin/python" -m pip install --quiet --no-input --disable-pip-version-check "$src" ||
            fail "pip install $src into $destdir$envdir failed (no network, or no index it can reach?)"
        if [ -n "$destdir" ]; then
            # built under DESTDIR, run from PREFIX: its scripts and its config name PREFIX
            for f in "$destdir$envdir"/bin/* "$destdir$envdir/pyvenv.cfg"; do
                if [ -f "$f" ] && [ ! -L "$f" ] && grep -IqF "$destdir$envdir" "$f" 2>/dev/null; then
                    sed "s|$destdir$envdir|$envdir|g" "$f" > "$f.tmp" && chmod --reference="$f" "$f.tmp" && mv "$f.tmp" "$f"
                fi
            done
        fi
        "$destdir$envdir/bin/python" -c 'import daq, calibrate' ||
            fail "the new environment $destdir$envdir does not import armcal"
        # one rename: the link names the old environment or the new one, never nothing
        ln -sfn "$build" "$destdir$prefix/venv.new" && mv -T "$destdir$prefix/venv.new" "$destdir$prefix/venv"
        echo "installed armcal $name in $destdir$envdir; $destdir$prefix/venv -> $build${live:+ (was $live, kept)}"
    fi
fi

# ---------------------------------------------------------------- the units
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
    # the service user: created when asked, in dialout (the board) and armcal
    if [ -n "$create_user" ]; then
        if [ -n "$destdir" ]; then
            echo "not creating the user $create_user under --destdir (on the station: useradd --system" \
                 "--home-dir /var/lib/armcal --no-create-home --shell /usr/sbin/nologin --groups dialout,armcal $create_user)"
        elif id "$create_user" >/dev/null 2>&1; then
            run usermod -aG dialout,armcal "$create_user"
        else
            run useradd --system --home-dir /var/lib/armcal --no-create-home --shell /usr/sbin/nologin \
                --groups dialout,armcal "$create_user"
        fi
    elif [ -z "$destdir" ] && id "$run_as" >/dev/null 2>&1; then
        run usermod -aG armcal "$run_as"
    elif [ -z "$destdir" ]; then
        echo "the user $run_as does not exist: create it with --create-user $run_as, or give --run-as USER" >&2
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
            echo "#"
            echo "# FILL IN before the first calibration is released (the certificate states them):"
            [ -n "$port" ] || echo "#   port                    in [armcal] below: the board ('armcal ports'; /dev/armcal-enc3 with the udev rule)"
            echo "#   [station.identity]      lab, arm_model, arm_serial"
            echo "#   [station.plate]         id, certificate: the plate's calibration certificate"
            echo "#   [station.gauge_blocks]  id, certificate, if you verify with gauge blocks"
            echo "#   [station.environment]   temperature_c: the lab's temperature"
            echo "#   [verification]          mpe_source, mpe_reference: where the MPEs come from"
            echo "# (the commented tables below; docs/verification.md, 'The certificate')"
            echo "[armcal]"
            if [ -n "$port" ]; then
                echo "port = \"$port\""
            else
                echo "# port = \"/dev/armcal-enc3\"   # FILL IN: the board; see 'armcal ports'"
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
            echo "promote = \"release\"   # the nightly job fits, verifies and certifies; a person puts it in service"
            echo "                        # (armcal release ID --by NAME); \"auto\": the promotion rules alone decide"
            echo "certificates_dir = \"$(dirname "$db")/certificates\"   # each run's verification and certificate"
        } > "$tmp"
        chmod 0644 "$tmp"
        mv "$tmp" "$conf"
        wrote_conf=1
        echo "installed $conf"
    fi
    [ -n "$port" ] || echo "no --port given: set 'port' in $confdir/armcal.toml ('armcal ports' lists the boards); the daemon does not start without it"
    [ "$wrote_conf" = 0 ] || echo "fill in what $confdir/armcal.toml marks FILL IN (the lab, the arm, the plate) before releasing a calibration"

    # the udev rule of the ENC3 board (docs/hardware.md): kept when one there differs from ours
    rule=99-armcal-rp2040.rules
    rules="$destdir/etc/udev/rules.d"
    if [ "$dry" = 1 ]; then
        echo "would install $rules/$rule unless one that differs is there"
    elif [ -f "$rules/$rule" ] && ! cmp -s "$here/udev/$rule" "$rules/$rule"; then
        echo "kept $rules/$rule (it differs from $here/udev/$rule: edited for a board?)"
    else
        mkdir -p "$rules"
        cp "$here/udev/$rule" "$rules/.$rule.tmp" && chmod 0644 "$rules/.$rule.tmp" && mv "$rules/.$rule.tmp" "$rules/$rule"
        echo "installed $rules/$rule (the board as /dev/armcal-enc3)"
        if [ -z "$destdir" ] && [ "$enable" = 1 ] && command -v udevadm >/dev/null 2>&1; then
            run udevadm control --reload
            run udevadm trigger --subsystem-match=tty
        fi
    fi

    # the command for the operators: the same environment as the units
    case "$armcal" in
        "$prefix"/*)
            bin="$destdir/usr/local/bin/armcal"
            if [ -e "$bin" ] && [ ! -L "$bin" ]; then
                echo "kept $bin (not a link; the installed command is $armcal)"
            elif [ "$dry" = 1 ]; then
                echo "would link $bin -> $armcal"
            else
                mkdir -p "$destdir/usr/local/bin" && ln -sfn "$armcal" "$bin" && echo "linked $bin -> $armcal"
            fi ;;
    esac
    echo "operators: sudo usermod -aG armcal NAME, then they log in again; check with: armcal status"
fi

if [ "$mode" = user ]; then
    echo "the board's udev rule needs root: sudo cp $here/udev/99-armcal-rp2040.rules /etc/udev/rules.d/" \
         "&& sudo udevadm control --reload && sudo udevadm trigger (docs/hardware.md)"
fi

# the docs the units' Documentation= names
if [ "$dry" = 1 ]; then
    echo "would copy the docs to $destdir$docdir"
else
    mkdir -p "$destdir$docdir"
    for doc in "$src"/docs/*.md; do
        cp "$doc" "$destdir$docdir/" && chmod 0644 "$destdir$docdir/$(basename "$doc")"
    done
    echo "installed the docs in $destdir$docdir"
fi

if [ "$enable" = 1 ]; then
    run $systemctl daemon-reload
    run $systemctl enable armcal.service armcal-nightly.timer
    # a running daemon restarts into the version just installed; a stopped one starts
    run $systemctl restart armcal.service
    run $systemctl start armcal-nightly.timer
    [ "$web" = 0 ] || { run $systemctl enable armcal-web.service; run $systemctl restart armcal-web.service; }
    if [ "$mode" = user ]; then journal="journalctl --user-unit"; else journal="journalctl -u"; fi
    echo "check with: $systemctl list-timers armcal-nightly.timer; $journal armcal-nightly"
else
    echo "not enabled; to start: $systemctl daemon-reload && $systemctl enable --now armcal.service armcal-nightly.timer"
fi
