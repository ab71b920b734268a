"""The store by table: the SQL text of each of the station's tables lives in its own module.

Every string in the product's code that names one of the station's tables in SQL
(``FROM t``, ``JOIN t``, ``INTO t``, ``UPDATE t``, ``TABLE t``) is in a module of
``daq/store/tables/`` or in the migrations; and each table module names only the
tables it declares (``OWNS``, and ``READS`` for a join). No database is opened but
one in memory, migrated once for the file; the tree is parsed once.
"""

from __future__ import annotations

import ast
import re
import sqlite3
from functools import cache
from pathlib import Path

import pytest
from sqlite_utils import Database

import daq.store.tables as tables_pkg
from daq.store.migrations import migrations
from daq.store.tables.base import Table

ROOT = Path(__file__).resolve().parents[3]
PRODUCT = ("armcal", "daq", "calibrate", "firmware_sim", "firmware")  # the shipped code (benchmarks fill
# their large fixtures and read files behind armcal's back with SQL of their own)
TABLES_DIR = ROOT / "daq" / "store" / "tables"
MIGRATIONS = (ROOT / "daq" / "store" / "migrations.py",)
NAMED = re.compile(r"\b(?:FROM|JOIN|INTO|UPDATE|TABLE)\s+([A-Za-z_][A-Za-z_0-9]*)\b(?!\()")


@pytest.fixture(scope="module")
def station_tables() -> frozenset[str]:
    conn = sqlite3.connect(":memory:")
    migrations.apply(Database(conn))
    names = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    conn.close()
    return frozenset(n for n in names if not n.startswith(("sqlite_", "_sqlite_")))


def _strings(tree: ast.AST) -> list[tuple[int, str]]:
    """Every string literal (f-strings by their literal parts, joined) that is not a docstring."""
    docstrings = {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
        and node.body and isinstance(node.body[0], ast.Expr) and isinstance(node.body[0].value, ast.Constant)
    }
    parts = {id(v) for node in ast.walk(tree) if isinstance(node, ast.JoinedStr) for v in node.values}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.JoinedStr):
            text = "".join(v.value if isinstance(v, ast.Constant) else " x " for v in node.values)
            found.append((node.lineno, text))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings | parts:
            found.append((node.lineno, node.value))
    return found


@cache
def _sql_names() -> dict[Path, list[tuple[int, str]]]:
    """Each product file's (line, table name) for every table named in SQL text."""
    out: dict[Path, list[tuple[int, str]]] = {}
    for top in PRODUCT:
        for path in sorted((ROOT / top).rglob("*.py")):
            if ".venv" in path.parts:
                continue
            text = path.read_text(encoding="utf-8")
            if not NAMED.search(text):  # no SQL-like words at all: nothing to parse
                out[path] = []
                continue
            out[path] = [(line, m.group(1)) for line, s in _strings(ast.parse(text)) for m in NAMED.finditer(s)]
    return out


def _table_classes() -> list[type[Table]]:
    return [getattr(tables_pkg, n) for n in tables_pkg.__all__
            if isinstance(getattr(tables_pkg, n), type) and issubclass(getattr(tables_pkg, n), Table)
            and getattr(tables_pkg, n) is not Table]


def test_no_sql_naming_a_station_table_outside_the_table_modules(station_tables):
    outside = [f"{path.relative_to(ROOT)}:{line}: {name}"
               for path, names in _sql_names().items()
               if path.parent != TABLES_DIR and path not in MIGRATIONS
               for line, name in names if name in station_tables]
    assert outside == []


def test_each_table_module_names_only_its_own_tables(station_tables):
    declared: dict[str, set[str]] = {}
    for cls in _table_classes():
        module = Path(__import__(cls.__module__, fromlist=["_"]).__file__).resolve()
        declared.setdefault(str(module), set()).update(cls.OWNS, cls.READS)
    assert set(declared) == {str(p) for p in TABLES_DIR.glob("*.py")} - {
        str(TABLES_DIR / f) for f in ("__init__.py", "base.py", "pose_columns.py")}
    strays = [f"{Path(m).name}:{line}: {name}"
              for m, allowed in declared.items()
              for line, name in _sql_names()[Path(m)]
              if name in station_tables and name not in allowed]
    assert strays == []
    assert [(path.name, line, name) for path, names in _sql_names().items() if path.name in ("base.py", "pose_columns.py")
            and path.parent == TABLES_DIR for line, name in names] == []


def test_every_station_table_has_one_owner(station_tables):
    owners: dict[str, list[str]] = {}
    for cls in _table_classes():
        for name in cls.OWNS:
            owners.setdefault(name, []).append(cls.__name__)
    assert {n: o for n, o in owners.items() if len(o) > 1} == {}
    assert set(owners) <= station_tables
    named_by_tables = {name for path, names in _sql_names().items() if path.parent == TABLES_DIR for _, name in names}
    assert named_by_tables & station_tables <= set(owners) | {r for cls in _table_classes() for r in cls.READS}


def test_the_rule_sees_sql_in_plain_and_formatted_strings():
    tree = ast.parse('x = "SELECT id FROM poses"\ny = f"UPDATE calibrations SET a = {1}"\n'
                     'z = "SELECT value FROM json_each(?)"\ndef f():\n    "Rows FROM poses, a docstring."\n')
    names = [m.group(1) for _, text in _strings(tree) for m in NAMED.finditer(text)]
    assert names == ["poses", "calibrations"]


def test_a_store_reaches_each_table_by_name(tmp_path):
    from daq.store.storage import open_store

    with open_store(tmp_path / "db.sqlite") as store:
        reached = {type(getattr(store, n)).__name__ for n in (
            "poses", "sessions", "board", "calibrations", "audit", "checks", "verifications", "certificates")}
    assert reached == {c.__name__ for c in _table_classes()}
