"""The code's size limits, read from the source's syntax trees (no module is imported).

Over ``armcal/``, ``daq/``, ``calibrate/``, ``firmware_sim/``, ``firmware/`` and ``benchmarks/``:
no function longer than 80 lines, none with more than 8 parameters (``self`` and ``cls`` not
counted: a frozen record instead), at most 20 ``dict[str, Any]`` outside the JSON (and TOML)
(de)serialisation at the edges (``EDGE_MODULES`` and ``EDGE_FUNCTIONS`` below, the same list as
docs/architecture.md); and in ``tests/``: one fake clock (``support.FakeClock``) and files named by
their subject. Each failure names every violation as ``path:line name (figure)``.

``python tests/test_code_limits.py`` prints the counts.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TREES = ("armcal", "daq", "calibrate", "firmware_sim", "firmware", "benchmarks")
MAX_FUNCTION_LINES = 80
MAX_PARAMETERS = 8
MAX_LOOSE_DICTS = 20

EDGE_MODULES = {
    "daq/service/ipc.py": "the daemon socket's wire codec: JSON lines in and out, error payloads, the client",
    "daq/web/api.py": "the web console's JSON bodies (each handler's answer is the body)",
    "daq/web/verification_api.py": "the web console's JSON bodies of the verification pages",
    "daq/web/live.py": "the web console's event stream: each event's JSON data",
    "daq/store/export.py": "export: the calibration as CSV rows and a JSON document",
    "firmware_sim/control.py": "the simulated board's JSON-lines control socket (armcal sim-ctl)",
}
"""Modules whose whole job is JSON at a boundary: every ``dict[str, Any]`` in them is a message."""

EDGE_FUNCTIONS = {
    "daq/service/daemon.py": ("_Client.send", "_Client.reply", "Daemon.greeting", "Daemon.handle_line",
                              "Daemon.answer", "Daemon.failed", "_result"),
    "daq/service/requests.py": ("request_id", "parse_request", "_validated"),
    "daq/service/replies.py": ("parse_event",),
    "armcal/errors.py": ("ArmcalError.wire_detail", "CaptureRefused.wire_detail", "DaemonNotRunning.wire_detail",
                         "ArmcalError.rebuilt", "ArmcalError._restore", "CaptureRefused._restore",
                         "DaemonNotRunning._restore"),
    "calibrate/station.py": ("station_from_mapping", "read_toml"),
    "calibrate/verification.py": ("Point.describe", "UncertaintyBudget.to_dict", "VerificationResult.to_dict"),
    "daq/settings.py": ("load_settings",),
    "daq/board/events.py": ("LinkEvent.detail", "link_event"),
    "daq/board/ports.py": ("SerialPort.to_dict",),
    "daq/cli/board_check_cmd.py": ("_encoder_record", "check_document"),
    "daq/cli/data_cmds.py": ("calibration_document",),
    "daq/cli/pose_cmds.py": ("PoseRow.to_dict", "pose_row", "write_json_array"),
    "daq/cli/sim_cmds.py": ("_request_of",),
    "daq/service/planning.py": ("plan_dict",),
    "daq/nightly/measure.py": ("Measurement.to_dict",),
    "daq/nightly/run.py": ("NightlyVerification.candidate_document", "NightlyVerification.document"),
    "daq/service/commands.py": ("StationService.reading_dict",),
    "firmware_sim/api.py": ("BoardApi.status", "BoardApi._link_status"),
    "firmware_sim/board.py": ("SimulatedBoard._link_status",),
    "firmware_sim/faults.py": ("_number", "fault_params"),
}
"""Functions (``Class.method`` or a module's function) that turn one message to or from JSON
(or a TOML file into a mapping): a socket's message, a ``--json`` document, a configuration file."""


@dataclass(frozen=True)
class Finding:
    """One place over a limit: where, what, and its figure."""

    path: str
    line: int
    name: str
    figure: int

    def __str__(self) -> str:
        return f"{self.path}:{self.line} {self.name} ({self.figure})"


@dataclass(frozen=True)
class Scan:
    """What the source trees hold against each limit."""

    long_functions: tuple[Finding, ...]
    many_parameters: tuple[Finding, ...]
    loose_dicts: tuple[Finding, ...]
    edge_dicts: tuple[Finding, ...]


Function = ast.FunctionDef | ast.AsyncFunctionDef


def _functions(tree: ast.Module) -> list[tuple[str, Function]]:
    """Every function of a module, nested ones too, with its qualified name (``Class.method``)."""
    return [(name, fn) for name, fn, _ in _walk(tree)[0]]


def _walk(tree: ast.Module, dicts_too: bool = True, aliases: frozenset[str] = frozenset()
          ) -> tuple[list[tuple[str, Function, str]], list[tuple[ast.expr, str]]]:
    """In one pass: each function (qualified name, node, the outermost function holding it) and,
    with ``dicts_too``, each ``dict[str, Any]`` with the outermost function holding it (else the
    class whose field it types; "" at module level), and each use of a name in ``aliases`` (an
    alias of one). Without, expressions are not entered (a function is a statement): the same
    functions at a fraction of the cost."""
    functions: list[tuple[str, Function, str]] = []
    dicts: list[tuple[ast.expr, str]] = []
    stack: list[tuple[ast.AST, str, str]] = [(tree, "", "")]
    while stack:
        node, prefix, outer = stack.pop()
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                name = prefix + child.name
                functions.append((name, child, outer or name))
                stack.append((child, name + ".", outer or name))
            elif isinstance(child, ast.ClassDef):
                stack.append((child, f"{prefix}{child.name}.", outer))
            elif dicts_too or not isinstance(child, ast.expr):
                if (isinstance(child, ast.Subscript) and is_loose_dict(child)) or (
                        isinstance(child, ast.Name) and child.id in aliases and isinstance(child.ctx, ast.Load)):
                    dicts.append((child, outer or prefix.removesuffix(".")))  # a class's field: the class
                stack.append((child, prefix, outer))
    return functions, dicts


def parameter_count(fn: Function) -> int:
    """Its parameters, ``*args`` and ``**kwargs`` included, a method's ``self`` or ``cls`` not."""
    a = fn.args
    named = [*a.posonlyargs, *a.args]
    count = len(named) + len(a.kwonlyargs) + (a.vararg is not None) + (a.kwarg is not None)
    return count - 1 if named and named[0].arg in ("self", "cls") else count


def _name(node: ast.expr) -> str:
    """A name or a dotted attribute as written (``Any``, ``typing.Any``, ``collections.abc.Mapping``), else ""."""
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        head = _name(node.value)
        return f"{head}.{node.attr}" if head else ""
    return ""


LOOSE_MAPPINGS = {f"{prefix}{name}" for name in ("Mapping", "MutableMapping")
                  for prefix in ("", "typing.", "abc.", "collections.abc.", "t.")} | {"dict", "Dict", "typing.Dict"}
"""What a ``[str, Any]`` makes an untyped mapping of: ``dict`` and every spelling of a mapping."""


def is_loose_dict(node: ast.AST) -> bool:
    """``dict[str, Any]`` (or ``Dict``, ``Mapping``, ``MutableMapping`` of ``str, Any``, ``typing.Any``),
    written anywhere."""
    return (isinstance(node, ast.Subscript) and _name(node.value) in LOOSE_MAPPINGS
            and isinstance(node.slice, ast.Tuple) and len(node.slice.elts) == 2
            and _name(node.slice.elts[0]) == "str" and _name(node.slice.elts[1]) in ("Any", "typing.Any"))


TYPE_ALIAS = getattr(ast, "TypeAlias", ())
"""``type X = ...`` (Python 3.12 on; nothing before)."""


def loose_aliases(tree: ast.Module) -> set[str]:
    """The names a module gives an untyped mapping (``JsonDict = dict[str, Any]``, ``X: TypeAlias = ...``,
    ``type X = ...``): each use of one is counted as the mapping it stands for."""
    names = set()
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            target, value = node.targets[0].id, node.value
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.value is not None:
            target, value = node.target.id, node.value
        elif isinstance(node, TYPE_ALIAS) and isinstance(node.name, ast.Name):  # Python 3.12 on
            target, value = node.name.id, node.value
        else:
            continue
        if any(is_loose_dict(n) for n in ast.walk(value)):
            names.add(target)
    return names


def _is_edge(path: str, where: str) -> bool:
    if path in EDGE_MODULES:
        return True
    return any(where == f or where.startswith(f + ".") for f in EDGE_FUNCTIONS.get(path, ()))


MAYBE_LOOSE = re.compile(r"Dict\[|dict\[\s*str|Mapping\[\s*str")
"""A file without this has no ``dict[str, Any]``: its expressions need not be walked."""
MAYBE_ALIAS = re.compile(r"^(?:type\s+)?\w+\s*(?::\s*\w*TypeAlias\s*)?=.*(?:Dict\[|dict\[\s*str|Mapping\[\s*str)", re.M)
"""A file without this gives no untyped mapping a name at module level: it need not be parsed for aliases."""


def _sources() -> list[Path]:
    return sorted(p for tree in TREES for p in (ROOT / tree).rglob("*.py")
                  if ".venv" not in p.parts and "node_modules" not in p.parts)


@cache
def scan() -> Scan:
    long_functions, many_parameters, loose, edge = [], [], [], []
    texts = {source.relative_to(ROOT).as_posix(): source.read_text(encoding="utf-8") for source in _sources()}
    # an alias is counted where it is used, in its own module or one importing it
    aliases = frozenset(name for path, text in texts.items() if MAYBE_ALIAS.search(text)
                        for name in loose_aliases(ast.parse(text, path)))
    uses_alias = re.compile(r"\b(?:" + "|".join(sorted(aliases)) + r")\b") if aliases else None
    for path, text in texts.items():
        dicts_too = MAYBE_LOOSE.search(text) is not None or (uses_alias is not None and uses_alias.search(text) is not None)
        functions, dicts = _walk(ast.parse(text, path), dicts_too=dicts_too, aliases=aliases)
        for name, fn, _ in functions:
            lines = (fn.end_lineno or fn.lineno) - fn.lineno + 1
            if lines > MAX_FUNCTION_LINES:
                long_functions.append(Finding(path, fn.lineno, name, lines))
            if (n := parameter_count(fn)) > MAX_PARAMETERS:
                many_parameters.append(Finding(path, fn.lineno, name, n))
        for node, where in dicts:
            (edge if _is_edge(path, where) else loose).append(Finding(path, node.lineno, where or "<module>", 1))
    key = lambda f: (f.path, f.line)  # noqa: E731 (one sort key, four lists)
    return Scan(*(tuple(sorted(found, key=key)) for found in (long_functions, many_parameters, loose, edge)))


def _listed(findings: tuple[Finding, ...]) -> str:
    return "\n".join(str(f) for f in findings)


def test_no_function_is_longer_than_80_lines():
    found = scan().long_functions
    assert not found, f"{len(found)} functions over {MAX_FUNCTION_LINES} lines (split into named steps):\n" \
                      + _listed(found)


def test_no_function_takes_more_than_8_parameters():
    found = scan().many_parameters
    assert not found, f"{len(found)} functions over {MAX_PARAMETERS} parameters (a frozen record instead):\n" \
                      + _listed(found)


def test_at_most_20_loose_dicts_outside_the_json_edges():
    loose = scan().loose_dicts
    per_module: dict[str, int] = {}
    for f in loose:
        per_module[f.path] = per_module.get(f.path, 0) + 1
    counts = "\n".join(f"{path}: {n}" for path, n in sorted(per_module.items()))
    assert len(loose) <= MAX_LOOSE_DICTS, (
        f"{len(loose)} dict[str, Any] outside the JSON edges, over {MAX_LOOSE_DICTS} (a typed record instead):\n"
        f"{counts}\n{_listed(loose)}")


def test_the_edges_named_are_in_the_code_and_on_the_architecture_page():
    page = (ROOT / "docs/architecture.md").read_text(encoding="utf-8")
    for path in EDGE_MODULES:
        assert (ROOT / path).is_file(), path
        assert f"`{path}`" in page, f"{path} is an edge the page does not name"
    for path, names in EDGE_FUNCTIONS.items():
        tree = ast.parse((ROOT / path).read_text(encoding="utf-8"))
        defined = {name for name, _, _ in _walk(tree, dicts_too=False)[0]}
        for name in names:
            assert name in defined, f"{path}: no function {name}"
            assert f"`{name}`" in page, f"{path} {name} is an edge the page does not name"


def test_the_scan_finds_what_it_is_meant_to_find():
    tree = ast.parse("class A:\n    def m(self, a, b, *c, d, **e): x: dict[str, Any] = {}\n"
                     "def f(a, /, b): return Dict[str, typing.Any], dict[str, int]\n")
    functions = dict(_functions(tree))
    assert parameter_count(functions["A.m"]) == 5 and parameter_count(functions["f"]) == 2
    functions_found, dicts = _walk(tree)
    assert [where for _, where in sorted(dicts, key=lambda d: d[0].lineno)] == ["A.m", "f"]
    assert sorted(outer for _, _, outer in functions_found) == ["A.m", "f"]


def test_another_spelling_or_an_alias_of_a_loose_dict_is_counted_as_one():
    tree = ast.parse("Json = dict[str, Any]\nRow: TypeAlias = Mapping[str, Any]\nOk = Mapping[str, int]\n"
                     "def f(a: collections.abc.MutableMapping[str, Any], b: Json) -> Row: ...\n"
                     "def g(a: Ok, b: dict[str, object]) -> None: ...\n")
    aliases = loose_aliases(tree)
    assert aliases == {"Json", "Row"}
    assert all(MAYBE_ALIAS.search(text) for text in ("Json = dict[str, Any]", "Row: TypeAlias = Mapping[str, Any]",
                                                     "type X = typing.Dict[str, Any]"))
    assert not MAYBE_ALIAS.search("    x = dict[str, Any]()\nOk = Mapping[int, Any]\n")  # not at module level, not str
    _, dicts = _walk(tree, aliases=frozenset(aliases))
    assert sorted(where for _, where in dicts) == ["", "", "f", "f", "f"]


# --- the tests' own shape ---------------------------------------------------------------------

TESTS = ROOT / "tests"
CLOCK_NAMES = {"clock", "monotonic", "perf_counter", "time", "time_ns", "now"}
"""Names a fake clock is given under (a keyword, an attribute, ``monkeypatch.setattr``'s name)."""


def _test_sources() -> list[Path]:
    return sorted(p for p in TESTS.rglob("*.py") if "node_modules" not in p.parts)


MAYBE_CLOCK = re.compile(r"Clock\b|setattr\([^)]{0,200}?[\"'](?:clock|monotonic|perf_counter|time|time_ns|now)[\"']"
                         r"|\b(?:clock|monotonic|perf_counter|time|time_ns|now)\s*=")
"""A test file without this makes no fake clock of its own (no class named ``...Clock``, no such name
given a value, no ``setattr`` of one): it need not be parsed."""


def _clock_styles(path: Path) -> list[str]:
    """The fake clocks a test file makes for itself, other than ``support.FakeClock``."""
    return clock_styles_in(path.read_text(encoding="utf-8"), path.relative_to(ROOT).as_posix())


def clock_styles_in(text: str, rel: str) -> list[str]:
    """The fake clocks the test source ``text`` (at ``rel``) makes for itself."""
    if not MAYBE_CLOCK.search(text):
        return []
    tree = ast.parse(text)
    local_functions = {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}
    found = []

    def homemade(value: ast.expr) -> bool:
        return isinstance(value, ast.Lambda) or (isinstance(value, ast.Name) and value.id in local_functions)

    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef) and node.name.endswith("Clock") and rel != "tests/support.py":
            found.append(f"{rel}:{node.lineno} class {node.name}")
        elif isinstance(node, ast.keyword) and node.arg in CLOCK_NAMES and homemade(node.value):
            found.append(f"{rel}:{node.value.lineno} {node.arg}= a function of its own")
        elif isinstance(node, ast.Assign) and homemade(node.value) and any(
                isinstance(t, ast.Attribute) and t.attr in CLOCK_NAMES for t in node.targets):
            found.append(f"{rel}:{node.lineno} an attribute {ast.unparse(node.targets[0])} set to its own function")
        elif (isinstance(node, ast.Call) and _name(node.func).endswith("setattr") and len(node.args) == 3
              and isinstance(node.args[1], ast.Constant) and node.args[1].value in CLOCK_NAMES
              and homemade(node.args[2])):
            found.append(f"{rel}:{node.lineno} setattr(..., {node.args[1].value!r}, its own function)")
    return found


def test_the_clock_rule_finds_each_homemade_clock_and_passes_the_shared_one():
    homemade = {
        "class StepClock:\n    pass\n": "class StepClock",
        "f(clock=lambda: 1.0)\n": "clock= a function of its own",
        "def tick():\n    return 1.0\nmonkeypatch.setattr(mod, 'perf_counter', tick)\n": "'perf_counter'",
        "store.monotonic = lambda: next(ticks)\n": "store.monotonic",
        "SimpleNamespace(\n    monotonic=lambda: t[0])\n": "monotonic= a function of its own",
    }
    for text, said in homemade.items():
        found = clock_styles_in(text, "tests/x.py")
        assert len(found) == 1 and said in found[0], (text, found)
    shared = "clock = FakeClock(5.0)\nSimpleNamespace(monotonic=clock)\nstore.monotonic = clock\nf(now=clock())\n"
    assert clock_styles_in(shared, "tests/x.py") == []


def test_the_tests_have_one_fake_clock():
    found = [style for path in _test_sources() for style in _clock_styles(path)]
    assert not found, "fake clocks other than support.FakeClock:\n" + "\n".join(found)


ROUND_WORDS = re.compile(r"(^|_)((first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|\d+(st|nd|rd|th))"
                         r"_(round|review|pass)|round_?\d+|reviews?|review_\w+)(_|$)")
"""A round of work in a test file's name: ``third_round``, ``round2``, ``review_fixes``, ``2nd_pass``."""


def test_a_round_of_work_is_told_from_a_subject():
    rounds = ("inputs_third_round", "daemon_round2", "review_fixes", "store_2nd_pass", "fourth_review")
    subjects = ("codec_round_trips", "daemon_refusals", "input_bounds", "round_robin_plan", "reviewed_release")
    assert all(ROUND_WORDS.search(n) for n in rounds) and not any(ROUND_WORDS.search(n) for n in subjects)


def test_test_files_are_named_by_their_subject_not_by_a_round_of_work():
    named = [p.relative_to(ROOT).as_posix() for p in TESTS.rglob("test_*.py")
             if ROUND_WORDS.search(p.stem.removeprefix("test_"))]
    assert not named, "test files named by a round of work, not by what they test:\n" + "\n".join(named)


if __name__ == "__main__":
    s = scan()
    print(f"functions over {MAX_FUNCTION_LINES} lines: {len(s.long_functions)}")
    print(f"functions over {MAX_PARAMETERS} parameters: {len(s.many_parameters)}")
    print(f"dict[str, Any]: {len(s.loose_dicts) + len(s.edge_dicts)} "
          f"({len(s.edge_dicts)} at the JSON edges, {len(s.loose_dicts)} elsewhere; at most {MAX_LOOSE_DICTS})")
    for f in (*s.long_functions, *s.many_parameters):
        print(" ", f)
