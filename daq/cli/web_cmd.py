"""``armcal web``: the station's console in a browser (a client of the daemon), and its tokens.

``armcal web grant LOGIN`` gives a person a token of their own (shown once,
kept hashed), ``armcal web revoke LOGIN`` withdraws it, ``armcal web grants``
lists them (daq/web/grants.py).
"""

from __future__ import annotations

import argparse
import sys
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
    p.add_argument("--tokens", metavar="FILE", type=Path,
                   help="the tokens file of armcal web grant (default: web-tokens.json beside the database)")
    p.set_defaults(func=cmd_web)
    actions = p.add_subparsers(dest="web_action", metavar="[ACTION]", parser_class=type(p),
                               help="grant, revoke or list the people's tokens (none: serve the console)")
    g = actions.add_parser("grant", parents=[common], help="give LOGIN a token of their own (shown once)",
                           description="Make a token for LOGIN and print it once; the tokens file keeps only "
                                       "its SHA-256 (mode 0600). A token LOGIN had before stops working. Every "
                                       "web action of that token records LOGIN.")
    g.add_argument("login", metavar="LOGIN", help="the person's login (a-z, 0-9, _ . -, at most 32)")
    g.add_argument("--release", action="store_true",
                   help="LOGIN may also release a calibration from the page (as armcal release --by LOGIN)")
    r = actions.add_parser("revoke", parents=[common], help="LOGIN's token stops working at once",
                           description="Withdraw LOGIN's token: the next request with it gets 401 (a running "
                                       "console reads the tokens file again when it changes).")
    r.add_argument("login", metavar="LOGIN", help="whose token")
    ls = actions.add_parser("grants", parents=[common], help="list the logins with a token",
                            description="Every login of the tokens file: may it release, granted, revoked.")
    ls.add_argument("--json", action="store_true", help="one JSON document (format 1)")
    for sp in (g, r, ls):
        sp.add_argument("--db", metavar="DB", default=argparse.SUPPRESS, help=DB_HELP)
        sp.add_argument("--tokens", metavar="FILE", type=Path, default=argparse.SUPPRESS,
                        help="the tokens file (default: web-tokens.json beside the database)")
        sp.set_defaults(func=cmd_web_tokens)


def cmd_web(args: argparse.Namespace) -> int:
    from daq.settings import load_settings
    from daq.web.server import ConsoleOptions, serve

    settings = load_settings(args.config, db=args.db, socket=args.socket)
    return serve(settings, ConsoleOptions(host=args.listen, port=args.port, url_file=args.url_file,
                                          tokens_file=args.tokens))


def cmd_web_tokens(args: argparse.Namespace) -> int:
    """``armcal web grant|revoke|grants``."""
    import json

    from daq.display import shown
    from daq.settings import load_settings
    from daq.timestamps import utc_now
    from daq.web.grants import grant, read_grants, revoke, tokens_path

    settings = load_settings(args.config, db=args.db)
    path = tokens_path(settings.db, args.tokens)
    protect = (settings.db,)
    if args.web_action == "grant":
        token, g = grant(path, args.login, args.release, utc_now(), protect)
        print(token)
        print(f"armcal web: a token for {g.login}{' (may release)' if g.may_release else ''} in {path}; it is "
              "shown only now: open the console's address with /?token= and it", file=sys.stderr)
    elif args.web_action == "revoke":
        g = revoke(path, args.login, utc_now(), protect)
        print(f"the token of {g.login} is revoked ({g.revoked_utc})")
    else:
        grants = read_grants(path)
        if args.json:
            print(json.dumps({"format": 1, "tokens_file": str(path), "grants": [
                {"login": g.login, "may_release": g.may_release, "granted_utc": g.granted_utc,
                 "revoked_utc": g.revoked_utc} for g in grants]}))
        else:
            for g in grants:
                print(f"{shown(g.login, 32):<32} {'release' if g.may_release else '-':<8} granted {g.granted_utc}"
                      + (f"  revoked {g.revoked_utc}" if g.revoked_utc else ""))
    return 0
