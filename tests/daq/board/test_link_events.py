"""The board's events: one frozen class each, the same records from the session to the web page."""

from __future__ import annotations

import ast
import dataclasses
import json
import re
from pathlib import Path

import pytest

from daq.board import events
from daq.board.events import (
    LINK_EVENTS,
    BoardBooted,
    Disconnected,
    LinkEvent,
    Stalled,
    WrongBoard,
    link_event,
)
from daq.service.replies import BoardEvent, parse_event

ROOT = Path(__file__).resolve().parents[3]
EXAMPLES = [BoardBooted(port="/dev/a", reason="watchdog"), Stalled(port="/dev/a", seconds=2.01),
            Disconnected(port="/dev/a", reason="read failed: EOF"),
            events.Reconnected(port="/dev/a", serial=None), WrongBoard(port="/dev/a", serial="B", expected="A"),
            events.PortRefused(port="/dev/a", reason="no such port")]


def test_every_event_has_a_class_of_its_own_and_a_kind_of_its_own():
    classes = [c for c in vars(events).values() if isinstance(c, type) and issubclass(c, LinkEvent)
               and c is not LinkEvent]
    assert sorted(LINK_EVENTS.values(), key=lambda c: c.kind) == sorted(classes, key=lambda c: c.kind)
    assert len({c.kind for c in classes}) == len(classes) and all(LINK_EVENTS[c.kind] is c for c in classes)
    assert {type(e) for e in EXAMPLES} == set(classes)
    with pytest.raises(dataclasses.FrozenInstanceError):
        EXAMPLES[0].port = "/dev/b"  # type: ignore[misc]
    assert set(classes) >= events.LINK_BREAKS


@pytest.mark.parametrize("record", EXAMPLES, ids=lambda e: e.kind)
def test_a_record_crosses_the_stream_and_comes_back_the_same(record):
    line = json.loads(json.dumps(BoardEvent.of(record).model_dump(mode="json")))
    assert line == {"event": "board", "kind": record.kind, "detail": record.detail()}
    back = parse_event(line)
    assert isinstance(back, BoardEvent) and back.link_event() == record


def test_a_kind_or_a_detail_of_a_newer_daemon_is_no_record():
    assert link_event("from_a_newer_board", {"port": "p"}) is None
    assert link_event("stall", {"port": "p"}) is None  # its seconds missing
    assert link_event("stall", {"port": "p", "seconds": 1.0, "new": 1}) == Stalled(port="p", seconds=1.0)


def _kinds_compared_in_python(path: Path) -> set[str]:
    """The strings a module compares with a board event's kind (``x.kind == "..."``, ``k in (...)``
    where ``k = x.kind``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    bound = {t.id for node in ast.walk(tree) if isinstance(node, ast.Assign)
             and isinstance(node.value, ast.Attribute) and node.value.attr == "kind"
             for t in node.targets if isinstance(t, ast.Name)}

    def is_kind(node: ast.expr) -> bool:
        return (isinstance(node, ast.Attribute) and node.attr == "kind") or (
            isinstance(node, ast.Name) and node.id in bound)

    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare) and is_kind(node.left):
            for right in node.comparators:
                found |= {n.value for n in ast.walk(right) if isinstance(n, ast.Constant) and isinstance(n.value, str)}
    return found


def _published(path: Path) -> set[str]:
    """The Server-Sent Events' names a module publishes (the first argument of ``_publish`` or ``sse``)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return {node.args[0].value for node in ast.walk(tree) if isinstance(node, ast.Call) and node.args
            and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)
            and getattr(node.func, "attr", getattr(node.func, "id", None)) in ("_publish", "sse")}


def test_the_web_console_and_its_page_name_only_the_kinds_there_are():
    """The page reads the stream the console publishes: it listens for exactly the events the
    console sends, and every board event kind the console or the page names is one of LINK_EVENTS."""
    live = ROOT / "daq/web/live.py"
    named = _kinds_compared_in_python(live)
    assert named and named <= set(LINK_EVENTS), named - set(LINK_EVENTS)
    page = "\n".join(p.read_text(encoding="utf-8") for p in sorted((ROOT / "daq/web/static").glob("*.js")))
    listened = set(re.findall(r"\bes\.addEventListener\(\s*[\"'](\w+)[\"']", page))
    assert listened and listened == _published(live), (listened, _published(live))
    page_kinds = set(re.findall(r"\.kind\s*[!=]==?\s*[\"'](\w+)[\"']", page))
    page_kinds |= {k for group in re.findall(r"\[([^\]]*)\]\.includes\([^)]*\.kind\)", page)
                   for k in re.findall(r"[\"'](\w+)[\"']", group)}
    assert page_kinds <= set(LINK_EVENTS), page_kinds - set(LINK_EVENTS)


def test_the_daemon_and_the_monitor_name_only_the_kinds_there_are():
    for path in (ROOT / "daq/service/commands.py", ROOT / "daq/cli/board_cmds.py"):
        assert _kinds_compared_in_python(path) <= set(LINK_EVENTS)
    tree = ast.parse((ROOT / "daq/cli/board_cmds.py").read_text(encoding="utf-8"))
    worded = {k.value for node in ast.walk(tree) if isinstance(node, ast.Dict) for k in node.keys
              if isinstance(k, ast.Constant) and k.value in LINK_EVENTS}
    assert worded == set(LINK_EVENTS)  # armcal monitor words every kind
