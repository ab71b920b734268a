"""Pose records across sessions: ``poses``, ``exclude`` and ``include``.

``poses`` lists the stored poses of every session (or one session, one
purpose, the excluded ones), each with where it was taken, its counts,
whether it is excluded and why, and whether it repeats an identical reading
of an earlier pose; ``exclude`` takes poses out of every later fit (soft
delete: the row stays) and ``include`` puts them back.  Each change is a row
of the audit trail (who, when, why), in the same transaction as the change.

The daemon's refusal of a pose already captured names that pose; the
capture commands word its remedy with this command
(:func:`daq.cli.pose_text.duplicate_refusal`).
"""

from __future__ import annotations

import argparse
import json
import os
from typing import TYPE_CHECKING, Any

from calibrate.errors import InputError
from daq.cli.options import DB_HELP
from daq.display import shown
from daq.numbers import id_arg
from daq.store.names import PURPOSES

if TYPE_CHECKING:
    from daq.store.storage import StoredPose


def _actor(args: argparse.Namespace) -> str:
    """Who makes the change: ``--by``, else the person behind sudo, else the operator's login name."""
    from daq.settings import default_operator

    return str(args.by or os.environ.get("SUDO_USER") or default_operator() or f"uid {os.getuid()}")


# ------------------------------------------------------------------- poses


def _reading(p: StoredPose) -> tuple[int, int, int, int, int, int]:
    """What makes two poses the same reading: their counts and their target (to the nanometre)."""
    return (*p.counts, *(round(v * 1e9) for v in p.position_m))  # type: ignore[return-value]


def pose_row(p: StoredPose, repeat_of: int | None, excluded_by: str | None) -> dict[str, Any]:
    """One pose as ``armcal poses --json`` prints it."""
    return {
        "id": p.id, "session_id": p.session_id, "purpose": p.purpose, "hole": p.hole, "height_mm": p.height_mm,
        "elbow": p.elbow, "counts": list(p.counts), "x_m": p.x_m, "y_m": p.y_m, "z_m": p.z_m,
        "taken_utc": p.host_utc or p.created_utc, "created_utc": p.created_utc, "forced": p.forced,
        "note": p.note, "excluded": p.excluded, "excluded_reason": p.excluded_reason,
        "excluded_utc": p.excluded_utc, "excluded_by": excluded_by if p.excluded else None,
        "repeat_of": repeat_of,
    }


def cmd_poses(args: argparse.Namespace) -> int:
    """List the stored poses of every session, in id order."""
    from daq.settings import load_settings
    from daq.store.storage import open_store

    settings = load_settings(args.config, db=args.db)
    if args.purpose is not None and args.purpose not in PURPOSES:
        raise InputError(f"unknown purpose {args.purpose!r} (choose {' or '.join(PURPOSES)})")
    first_of: dict[tuple[int, ...], int] = {}
    rows: list[dict[str, Any]] = []
    with open_store(settings.db, create=False) as store:
        if args.session is not None:
            store.session(args.session)  # a clear error for a session that does not exist
        excluded_by = {a.pose_id: a.actor for a in store.audit(action="exclude")}  # the latest exclusion
        for p in store.iter_poses(include_excluded=True, session_id=args.session, purpose=args.purpose,
                                  only_excluded=args.excluded):
            repeat_of = None
            if not p.excluded:  # what the fits use: an excluded pose repeats nothing
                first = first_of.setdefault((*_reading(p), PURPOSES.index(p.purpose)), p.id)
                repeat_of = None if first == p.id else first
            rows.append(pose_row(p, repeat_of, excluded_by.get(p.id)))
    if args.json:
        print(json.dumps(rows, allow_nan=False))
        return 0
    where = (f" in session {args.session}" if args.session is not None else "") + (
        f" ({args.purpose})" if args.purpose else "")
    if not rows:
        print(f"no {'excluded ' if args.excluded else ''}poses{where} in {settings.db}")
        return 0
    print(f"{'id':>7} {'session':>7} {'purpose':<12} {'hole':<5}{'height':>7} {'elbow':<6}"
          f"{'counts':<16} {'taken (UTC)':<20} status")
    for r in rows:
        status = []
        if r["excluded"]:
            by = f" by {shown(r['excluded_by'], 64)}" if r["excluded_by"] else ""
            status.append(f"excluded{by}: {shown(r['excluded_reason'] or '', 200)}")
        if r["repeat_of"] is not None:
            status.append(f"repeats pose {r['repeat_of']} (identical reading)")
        if r["forced"]:
            status.append("forced")
        height = "" if r["height_mm"] is None else f"{r['height_mm']:g}"
        counts = " ".join(str(c) for c in r["counts"])
        print(f"{r['id']:>7} {'' if r['session_id'] is None else r['session_id']:>7} {r['purpose']:<12} "
              f"{shown(r['hole'] or '', 5):<5}{height:>7} {r['elbow'] or '':<6}{counts:<16} "
              f"{str(r['taken_utc'])[:19]:<20} {'; '.join(status) or 'used'}")
    n_excluded = sum(r["excluded"] for r in rows)
    repeats = sum(r["repeat_of"] is not None for r in rows)
    summary = f"{len(rows)} pose{'s' if len(rows) != 1 else ''}{where}"
    if not args.excluded:
        summary += f", {n_excluded} excluded"
    if repeats:
        summary += (f"; {len(rows) - repeats} distinct readings: {repeats} repeat an identical reading of an "
                    "earlier pose and add no information (exclude them: armcal exclude ID... --reason TEXT)")
    print(summary)
    return 0


# --------------------------------------------------------- exclude/include


def _describe(p: StoredPose) -> str:
    where = (f"{p.hole} at {p.height_mm:g} mm" if p.hole and p.height_mm is not None else
             f"({p.x_m:.4f}, {p.y_m:.4f}, {p.z_m:.4f}) m")
    return f"pose {p.id} ({shown(where, 64)}, elbow {p.elbow or '?'}, {p.purpose}, session {p.session_id})"


def cmd_exclude(args: argparse.Namespace) -> int:
    """Exclude poses from every later fit, all of them or none, each with an audit row."""
    reason = args.reason.strip()
    if not reason:
        raise InputError("--reason needs a few words: why these poses are excluded (kept in the audit trail)")
    return _change(args, exclude=True, reason=reason)


def cmd_include(args: argparse.Namespace) -> int:
    """Put excluded poses back into the fits, each with an audit row."""
    return _change(args, exclude=False, reason=(args.reason or "").strip() or None)


def _change(args: argparse.Namespace, exclude: bool, reason: str | None) -> int:
    from daq.settings import load_settings
    from daq.store.storage import open_store

    settings = load_settings(args.config, db=args.db)
    actor = _actor(args)
    ids = list(dict.fromkeys(args.ids))  # each once, in the order given
    lines = []
    with open_store(settings.db, create=False) as store, store.transaction():
        poses = [store.pose(pid) for pid in ids]  # every id checked before anything changes
        for p in poses:
            if exclude and p.excluded:
                lines.append(f"{_describe(p)} was already excluded ({shown(p.excluded_reason or '', 200)}): unchanged")
            elif not exclude and not p.excluded:
                lines.append(f"{_describe(p)} is not excluded: unchanged")
            elif exclude:
                store.exclude_pose(p.id, reason or "", actor=actor)
                lines.append(f"excluded {_describe(p)}: {shown(reason or '', 200)}")
            else:
                store.include_pose(p.id, actor=actor, reason=reason)
                lines.append(f"included {_describe(p)} again (it was excluded: {shown(p.excluded_reason or '', 200)})")
        kept = store.pose_count()
    print("\n".join(lines))
    print(f"{kept} calibration pose{'s' if kept != 1 else ''} in {settings.db} for the next fit; "
          f"recorded in the audit trail as done by {shown(actor, 64)}")
    return 0


# ---------------------------------------------------------------- register


def register(subparsers: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add ``poses``, ``exclude`` and ``include`` to the ``armcal`` parser."""
    p = subparsers.add_parser(
        "poses", parents=[common], help="list the stored poses of every session",
        description="List the stored poses, oldest first, across every session: id, session, purpose, "
        "hole and height, elbow, counts, when taken, and whether each is excluded (why, by whom) or "
        "repeats an identical reading of an earlier pose (same counts at the same target).",
    )
    p.add_argument("--db", metavar="DB", help=DB_HELP)
    p.add_argument("--session", type=id_arg, metavar="ID", help="only the poses of this session")
    p.add_argument("--purpose", choices=PURPOSES, help="only calibration or only verification poses")
    p.add_argument("--excluded", action="store_true", help="only the excluded poses")
    p.add_argument("--json", action="store_true", help="print a JSON array, one object a pose")
    p.set_defaults(func=cmd_poses)

    for name, func, what in (("exclude", cmd_exclude, "take poses out of every later fit (the rows stay)"),
                             ("include", cmd_include, "put excluded poses back into the fits")):
        p = subparsers.add_parser(
            name, parents=[common], help=what,
            description=f"{what[0].upper() + what[1:]}; every pose named, or none (an unknown id changes "
            "nothing). Each change is a row of the audit trail: who, when, why.",
        )
        p.add_argument("ids", type=id_arg, nargs="+", metavar="ID", help="pose id (see armcal poses)")
        p.add_argument("--db", metavar="DB", help=DB_HELP)
        p.add_argument("--reason", required=name == "exclude", metavar="TEXT",
                       help="why (kept in the audit trail)" + (", required" if name == "exclude" else ""))
        p.add_argument("--by", metavar="NAME", help="who makes the change (default: your login name)")
        p.set_defaults(func=func)
