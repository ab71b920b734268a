"""What docs/architecture.md says that a test can check: the layering table, every ``--json``
document's ``format``, the tests' layout and the static checks' ignore list."""

from __future__ import annotations

import ast
import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGE = (ROOT / "docs/architecture.md").read_text(encoding="utf-8")

NO_FORMAT = {
    ("pose_cmds.py", "row"): "armcal poses --json: an array of rows, written a row at a time (the page names it)",
    ("sim_cmds.py", "reply"): "armcal sim-ctl: the simulator's own reply, passed through",
    ("board_cmds.py", "monitor_record"): "armcal monitor --jsonl: a stream of records, not a --json document",
    ("board_cmds.py", "summary"): "armcal monitor --jsonl: the stream's last record",
}
"""The JSON the CLI prints without a ``format``, and why."""


def test_the_layering_table_on_the_page_is_the_one_the_imports_are_checked_against():
    from test_foundation import MAY_IMPORT

    rows = re.findall(r"^\| `?([\w.]+)`? \| (.+) \|$", PAGE, flags=re.MULTILINE)
    table = {part: set() if allowed.strip() == "nothing" else
             {a.strip().strip("`") for a in allowed.split(",")} for part, allowed in rows if part != "part"}
    expected = {part: allowed - {part} for part, allowed in MAY_IMPORT.items()}
    assert table == expected


def _outer_functions(tree: ast.Module) -> list[ast.FunctionDef]:
    """The module's functions and methods (the functions nested in them are inside them)."""
    outer = [n for n in tree.body if isinstance(n, ast.FunctionDef)]
    return outer + [f for c in tree.body if isinstance(c, ast.ClassDef) for f in c.body
                    if isinstance(f, ast.FunctionDef)]


def _functions_returning_a_format(tree: ast.Module) -> set[str]:
    """The module's functions whose body builds a dict with a ``"format"`` key."""
    return {fn.name for fn in _outer_functions(tree)
            if any(isinstance(d, ast.Dict) and _has_format(d) for d in ast.walk(fn))}


def _has_format(node: ast.Dict) -> bool:
    return any(isinstance(k, ast.Constant) and k.value == "format" for k in node.keys)


def _printed_documents() -> list[tuple[str, str, bool]]:
    """Each ``json.dumps(...)`` the CLI prints: (module, what it dumps, whether it has a format)."""
    trees = {p.name: ast.parse(p.read_text(encoding="utf-8")) for p in sorted((ROOT / "daq/cli").glob("*.py"))}
    makers = set().union(*(_functions_returning_a_format(t) for t in trees.values()))
    found = []
    for name, tree in trees.items():
        for fn in _outer_functions(tree):  # a function and the functions nested in it, walked once
            assigned: dict[str, list[ast.expr]] = {}
            for node in ast.walk(fn):
                if isinstance(node, ast.Assign | ast.AnnAssign) and node.value is not None:
                    targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                    for t in targets:
                        if isinstance(t, ast.Name):
                            assigned.setdefault(t.id, []).append(node.value)
            for node in ast.walk(fn):
                if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                        and node.func.attr == "dumps" and getattr(node.func.value, "id", None) == "json"):
                    continue
                doc = node.args[0]

                def has(value: ast.expr) -> bool:
                    if isinstance(value, ast.Dict):
                        return _has_format(value)
                    if isinstance(value, ast.Call):
                        return getattr(value.func, "id", getattr(value.func, "attr", None)) in makers
                    return False

                if isinstance(doc, ast.Name) and doc.id in assigned:
                    ok, what = all(has(v) for v in assigned[doc.id]), doc.id
                elif isinstance(doc, ast.Call):
                    ok, what = has(doc), str(getattr(doc.func, "id", getattr(doc.func, "attr", "?")))
                elif isinstance(doc, ast.Dict):
                    ok = has(doc)
                    what = next((k.value for k in doc.keys if isinstance(k, ast.Constant)), "a dict")
                else:
                    ok, what = False, ast.unparse(doc)
                found.append((name, str(what), ok))
    return found


def test_every_json_document_the_cli_prints_has_a_format():
    printed = _printed_documents()
    assert len(printed) >= 15  # the documents are found
    missing = {(name, what) for name, what, ok in printed if not ok}
    assert missing == set(NO_FORMAT), sorted(missing ^ set(NO_FORMAT))
    assert "armcal poses --json" in PAGE  # the one --json document without a format is named there


def test_the_tests_are_laid_out_as_the_page_says():
    listed = re.search(r"`tests/daq/\{([\w,]+)\}`", PAGE)
    assert listed is not None
    daq_tests = {p.name for p in (ROOT / "tests/daq").iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert set(listed.group(1).split(",")) == daq_tests
    top = {p.name for p in (ROOT / "tests").iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert top == {"calibrate", "daq", "firmware_sim", "firmware"}
    for package in daq_tests:  # each folder of tests is a part of the code
        assert (ROOT / "daq" / package).is_dir(), package


def test_the_static_checks_ignore_what_the_page_says():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    ignored = {m.split(".")[0] for o in config["tool"]["mypy"]["overrides"] if o.get("ignore_missing_imports")
               for m in o["module"]}
    names = {"serial": "pyserial", "scipy": "scipy", "tqdm": "tqdm", "threadpoolctl": "threadpoolctl"}
    said = re.search(r"only\s+the imports of ([\w ,]+?), which ship no type", PAGE)
    assert said is not None
    assert {n.strip() for n in re.split(r",| and ", said.group(1)) if n.strip()} == {names[m] for m in ignored}
    assert set(config["tool"]["mypy"]["files"]) == {"daq", "calibrate", "firmware_sim", "armcal"}


def test_what_the_page_says_of_errors_is_what_the_code_has():
    from armcal import errors
    from daq.service.ipc import error_from_payload, error_payload
    from daq.web.api import ERROR_STATUS

    assert "the client raises the same class again" in PAGE
    for cls in errors.ERRORS_BY_CODE.values():
        assert type(error_from_payload(error_payload(cls.rebuilt("what went wrong")))) is cls
    assert "ERROR_STATUS" in PAGE and ERROR_STATUS[errors.NotFound] == 404
