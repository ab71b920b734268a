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
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TextIO

from calibrate.errors import InputError
from daq.cli.options import DB_HELP, person_arg
from daq.display import shown
from daq.numbers import id_arg
from daq.store.names import PURPOSES

if TYPE_CHECKING:
    from daq.store.queries import PoseFilter
    from daq.store.storage import Store, StoredPose


def actor_of(args: argparse.Namespace) -> str:
    """Who makes the change: ``--by``, else the person behind sudo, else the operator's login name."""
    from daq.settings import default_operator

    return str(args.by or os.environ.get("SUDO_USER") or default_operator() or f"uid {os.getuid()}")


# ------------------------------------------------------------------- poses


@dataclass(frozen=True)
class PoseRow:
    """One pose as ``armcal poses`` lists it: the stored pose, the earlier pose it repeats the reading
    of (None: none), and who excluded it (None: not excluded, or not recorded)."""

    pose: StoredPose
    repeat_of: int | None
    excluded_by: str | None

    def to_dict(self) -> dict[str, Any]:
        """The row as ``armcal poses --json`` prints it."""
        return pose_row(self.pose, self.repeat_of, self.excluded_by)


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


def pose_rows(store: Store, which: PoseFilter, page_size: int = 1000) -> Iterator[PoseRow]:
    """Every pose of ``which`` as a :class:`PoseRow`, oldest first, read a page at a time as it is asked
    for (a million poses: one page of them in memory, and the first printed before the last is read)."""
    from daq.store.queries import RepeatFinder, iter_pose_pages

    with RepeatFinder() as repeats:
        for page in iter_pose_pages(store, which, page_size):
            firsts = repeats.page(page)
            by = store.audit.excluded_by([p.id for p in page if p.excluded])
            for p, first in zip(page, firsts):
                yield PoseRow(p, first, by.get(p.id) if p.excluded else None)


def write_json_array(rows: Iterable[dict[str, Any]], out: TextIO) -> int:
    """Write ``rows`` as one JSON array, one object a line, each as soon as it comes; how many."""
    n = 0
    for row in rows:
        out.write(("[" if n == 0 else ",\n") + json.dumps(row, allow_nan=False))
        n += 1
    out.write("]\n" if n else "[]\n")
    return n


def _status_text(r: PoseRow) -> str:
    p, status = r.pose, []
    if p.excluded:
        by = f" by {shown(r.excluded_by, 64)}" if r.excluded_by else ""
        status.append(f"excluded{by}: {shown(p.excluded_reason or '', 200)}")
    if r.repeat_of is not None:
        status.append(f"repeats pose {r.repeat_of} (identical reading)")
    if p.forced:
        status.append("forced")
    return "; ".join(status) or "used"


def _line(r: PoseRow) -> str:
    p = r.pose
    height = "" if p.height_mm is None else f"{p.height_mm:g}"
    counts = " ".join(str(c) for c in p.counts)
    return (f"{p.id:>7} {'' if p.session_id is None else p.session_id:>7} {p.purpose:<12} "
            f"{shown(p.hole or '', 5):<5}{height:>7} {p.elbow or '':<6}{counts:<16} "
            f"{str(p.host_utc or p.created_utc)[:19]:<20} {_status_text(r)}")


def _print_table(rows: Iterator[PoseRow], args: argparse.Namespace, db: object) -> None:
    """The table, a line a pose as it is read, then the line that counts them."""
    where = (f" in session {args.session}" if args.session is not None else "") + (
        f" ({args.purpose})" if args.purpose else "")
    n = n_excluded = repeats = 0
    for r in rows:
        if n == 0:
            print(f"{'id':>7} {'session':>7} {'purpose':<12} {'hole':<5}{'height':>7} {'elbow':<6}"
                  f"{'counts':<16} {'taken (UTC)':<20} status")
        print(_line(r))
        n, n_excluded, repeats = n + 1, n_excluded + r.pose.excluded, repeats + (r.repeat_of is not None)
    if not n:
        print(f"no {'excluded ' if args.excluded else ''}poses{where} in {db}")
        return
    summary = f"{n} pose{'s' if n != 1 else ''}{where}"
    if not args.excluded:
        summary += f", {n_excluded} excluded"
    if repeats:
        summary += (f"; {n - repeats} distinct readings: {repeats} repeat an identical reading of an "
                    "earlier pose and add no information (exclude them: armcal exclude ID... --reason TEXT)")
    print(summary)


def cmd_poses(args: argparse.Namespace) -> int:
    """List the stored poses of every session, in id order, each as it is read."""
    from daq.settings import load_settings
    from daq.store.queries import PoseFilter
    from daq.store.storage import open_store

    settings = load_settings(args.config, db=args.db)
    if args.purpose is not None and args.purpose not in PURPOSES:
        raise InputError(f"unknown purpose {args.purpose!r} (choose {' or '.join(PURPOSES)})")
    with open_store(settings.db, create=False) as store:
        if args.session is not None:
            store.sessions.get(args.session)  # a clear error for a session that does not exist
        which = PoseFilter(session_id=args.session, purpose=args.purpose, excluded="only" if args.excluded else "yes")
        rows = pose_rows(store, which)
        if args.json:
            write_json_array((row.to_dict() for row in rows), sys.stdout)
        else:
            _print_table(rows, args, settings.db)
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
    actor = actor_of(args)
    ids = list(dict.fromkeys(args.ids))  # each once, in the order given
    lines = []
    with open_store(settings.db, create=False) as store, store.transaction():
        poses = [store.poses.get(pid) for pid in ids]  # every id checked before anything changes
        for p in poses:
            if exclude and p.excluded:
                lines.append(f"{_describe(p)} was already excluded ({shown(p.excluded_reason or '', 200)}): unchanged")
            elif not exclude and not p.excluded:
                lines.append(f"{_describe(p)} is not excluded: unchanged")
            elif exclude:
                store.poses.exclude(p.id, reason or "", actor=actor)
                lines.append(f"excluded {_describe(p)}: {shown(reason or '', 200)}")
            else:
                store.poses.include(p.id, actor=actor, reason=reason)
                lines.append(f"included {_describe(p)} again (it was excluded: {shown(p.excluded_reason or '', 200)})")
        kept = store.poses.count()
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
        p.add_argument("--by", metavar="NAME", type=person_arg, help="who makes the change (default: your login name)")
        p.set_defaults(func=func)
