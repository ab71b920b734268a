"""``armcal web``: the station's console in a browser (a client of the daemon)."""

from __future__ import annotations

import argparse
from pathlib import Path

from daq.cli.options import DB_HELP
from daq.numbers import int_arg


def register(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    from daq.web.server import DEFAULT_HOST, DEFAULT_PORT

    p = sub.add_parser(
        "web", parents=[common], help="the station's console in a browser: live plate map, capture, history",
        description="Serve the station's console: a live plate map to capture from, the plan and the "
                    "lab's view of poses and calibrations. It is a client of the daemon (armcal serve), "
                    "which stays the only owner of the board and writer of poses. The first line printed "
                    "is the URL with the token every request needs; open it in a browser.")
    p.add_argument("--socket", metavar="PATH", help="the daemon's socket ($ARMCAL_SOCKET)")
    p.add_argument("--db", metavar="DB", help=DB_HELP)
    p.add_argument("--port", type=int_arg, default=DEFAULT_PORT, metavar="N",
                   help=f"TCP port (default {DEFAULT_PORT}; 0 takes a free one)")
    p.add_argument("--listen", metavar="ADDRESS", default=DEFAULT_HOST,
                   help=f"address to listen on (default {DEFAULT_HOST}, this machine only); another address "
                        "opens the console to the network, and the command says so")
    p.add_argument("--url-file", metavar="PATH", type=Path,
                   help="also write the URL (with its token) to PATH, mode 0600, removed at exit (for a "
                        "service: contrib/systemd/armcal-web.service)")
    p.set_defaults(func=cmd_web)


def cmd_web(args: argparse.Namespace) -> int:
    from daq.settings import load_settings
    from daq.web.server import serve

    settings = load_settings(args.config, db=args.db, socket=args.socket)
    return serve(settings, host=args.listen, port=args.port, url_file=args.url_file)
