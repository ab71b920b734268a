"""The project's foundation: station defaults, configuration, the pure core."""

import ast
import functools
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibrate.errors import ConfigError, InputError
from calibrate.kinematics import angles_to_counts, counts_to_angles_deg, forward_kinematics_m
from calibrate.params import nominal_vector
from calibrate.station import StationConfig, all_holes, plate_hole
from daq.settings import load_settings


def test_plate_holes_match_station_md():
    plate = StationConfig().plate
    a1 = plate_hole(plate, "A1", 0)
    j15 = plate_hole(plate, "j15", 80)
    c7 = plate_hole(plate, "C7", 40)
    assert a1.position_m == pytest.approx((-0.300, -0.140, 0.0))
    assert j15.position_m == pytest.approx((-0.120, 0.140, 0.080))
    assert c7.position_m == pytest.approx((-0.260, -0.020, 0.040))
    assert len(all_holes(plate, 0)) == 150


@pytest.mark.parametrize("label,height", [("K1", 0), ("A16", 0), ("A0", 0), ("7C", 0), ("C7", 20)])
def test_bad_hole_or_height_is_an_input_error(label, height):
    with pytest.raises(InputError):
        plate_hole(StationConfig().plate, label, height)


def test_a_count_reads_as_the_centre_of_its_bin():
    """station.md revision 2: count 512 reads +0.176 deg, the middle of the bin that starts at 0."""
    enc = StationConfig().encoders
    half = 0.5 * 360 / 1024
    angles = counts_to_angles_deg(np.array([[512, 512, 512], [0, 256, 1023]]), enc.zeros_deg)
    assert angles[0] == pytest.approx([half, half, half])
    assert angles[1] == pytest.approx([-180.0 + half, -90.0 + half, 180.0 - half])
    counts = angles_to_counts(angles, enc.zeros_deg)
    assert counts.tolist() == [[512, 512, 512], [0, 256, 1023]]


def test_nominal_tip_at_zero_angles():
    p = nominal_vector(StationConfig())
    tip = forward_kinematics_m(p, np.zeros((1, 3)))
    assert tip[0] == pytest.approx([-0.51 + 0.31 + 0.15, 0.0, 0.10])


def test_config_file_overrides_and_names_bad_field(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text("[station.arm]\na0_m = -0.512\n")
    assert load_settings(good).station.arm.a0_m == -0.512
    bad = tmp_path / "bad.toml"
    bad.write_text("[station.arm]\na0_m = 'long'\n")
    with pytest.raises(ConfigError, match=r"station\.arm\.a0_m"):
        load_settings(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_settings(tmp_path / "missing.toml")


IO_MODULES = ("serial", "sqlite3", "_sqlite3", "sqlite_utils", "socket", "threading", "_thread")
PURE_DAQ = ("daq.enc3.codec", "daq.enc3.link_stats", "daq.board.session", "daq.board.events", "daq.nightly.promotion",
            "daq.board.check")
"""The pure parts of daq: the codec, the link bookkeeping, the board session, the promotion rules and
the board check's verdict."""


def _calibrate_modules() -> list[str]:
    import pkgutil

    import calibrate

    return ["calibrate." + m.name for m in pkgutil.iter_modules(calibrate.__path__)]


PURE_PARTS = {
    "calibrate": ("daq", "firmware_sim"),
    "daq-pure": ("firmware_sim", "daq.board.driver", "daq.service.daemon", "daq.store.storage", "daq.service.ipc"),
}
"""Each pure part and what, besides the I/O modules, importing it must not load."""


def test_pure_modules_import_no_io_modules():
    # numpy, scipy and pydantic are the core's allowed dependencies and may
    # import what they like; the pure modules themselves must add no I/O module.
    # One interpreter, the parts in turn (calibrate first: it adds none of what daq-pure may not add).
    parts = {"calibrate": _calibrate_modules(), "daq-pure": list(PURE_DAQ)}
    checks = {part: (parts[part], list(IO_MODULES + forbidden)) for part, forbidden in PURE_PARTS.items()}
    code = (
        "import importlib, json, sys, numpy, scipy.optimize, scipy.linalg, pydantic, tomllib\n"
        "bad = {}\n"
        f"for part, (names, roots) in {checks!r}.items():\n"
        "    before = set(sys.modules)\n"
        "    for name in names:\n"
        "        importlib.import_module(name)\n"
        "    added = set(sys.modules) - before\n"
        "    bad[part] = sorted(m for m in added if any(m == b or m.startswith(b + '.') for b in roots))\n"
        "print(json.dumps(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == {"calibrate": [], "daq-pure": []}


@functools.cache
def _parsed(path: Path) -> ast.Module:
    """A source file's syntax tree, parsed once for all the tests that read import statements."""
    return ast.parse(path.read_text(encoding="utf-8"))


def _project_imports(module: str) -> set[str]:
    """Every module named by an import statement of ``module`` and, transitively,
    of the calibrate and daq modules it imports."""
    import importlib.util

    seen: set[str] = set()
    named: set[str] = set()
    todo = [module]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        spec = importlib.util.find_spec(name)
        if spec is None or not spec.origin or not spec.origin.endswith(".py"):
            continue
        tree = _parsed(Path(spec.origin))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                found = [node.module]
            else:
                continue
            for f in found:
                named.add(f)
                if f.split(".")[0] in ("armcal", "calibrate", "daq"):
                    todo.append(f)
    return named


@pytest.mark.parametrize("module", [*PURE_DAQ, *_calibrate_modules()])
def test_pure_modules_name_no_io_module_even_when_numpy_loaded_it(module):
    # numpy and scipy load threading and socket themselves, so the check above
    # cannot see a pure module importing them: read the import statements too.
    named = _project_imports(module)
    assert not sorted(n for n in named if n.split(".")[0] in IO_MODULES)
    assert not sorted(n for n in named if n.startswith(("daq.board.driver", "daq.service.daemon", "firmware_sim")))


SIM_PURE = ("firmware_sim.engine", "firmware_sim.arm", "firmware_sim.corrupt", "firmware_sim.faults",
            "firmware_sim.encoders")
"""The simulated board's behaviour: a state machine fed bytes and a clock, as the host's session is."""


@pytest.mark.parametrize("module", SIM_PURE)
def test_the_simulated_boards_engine_reads_no_clock_and_touches_no_descriptor(module):
    named = _project_imports(module)
    forbidden = (*IO_MODULES, "os", "select", "selectors", "time", "termios", "fcntl", "tty", "pty")
    assert not sorted(n for n in named if n.split(".")[0] in forbidden)
    assert not sorted(n for n in named if n in ("firmware_sim.board", "firmware_sim.wire", "firmware_sim.control",
                                                "firmware_sim.virtual"))


# What each part of the tree may import (besides the standard library and
# third-party packages): the layering docs/architecture.md draws, kept true.
BASICS = {"daq", "daq.settings", "daq.numbers", "daq.display", "daq.timestamps"}
MAY_IMPORT = {
    "armcal": set(),
    "calibrate": {"armcal"},
    "basics": {"armcal", "calibrate", "basics"},
    "daq.enc3": {"armcal", "calibrate", "basics"},
    "daq.board": {"armcal", "calibrate", "basics", "daq.enc3"},
    "daq.store": {"armcal", "calibrate", "basics"},
    "daq.service": {"armcal", "calibrate", "basics", "daq.board", "daq.enc3", "daq.store"},
    "daq.nightly": {"armcal", "calibrate", "basics", "daq.store"},
    "daq.web": {"armcal", "calibrate", "basics", "daq.store", "daq.service", "daq.nightly"},
    "daq.cli": {"armcal", "calibrate", "basics", "daq.enc3", "daq.board", "daq.store", "daq.service", "daq.nightly",
                "daq.web", "firmware_sim"},
    "firmware_sim": {"armcal", "calibrate", "daq.enc3"},
}


def _part(module: str) -> str | None:
    top = module.split(".")
    if top[0] in ("armcal", "calibrate", "firmware_sim"):
        return top[0]
    if top[0] != "daq":
        return None
    if module in BASICS or module == "daq.__main__":
        return "basics" if module != "daq.__main__" else "daq.cli"
    return ".".join(top[:2])


def test_each_part_of_the_tree_imports_only_the_parts_below_it():
    root = Path(__file__).resolve().parents[1]
    wrong = []
    for package in ("armcal", "calibrate", "daq", "firmware_sim"):
        for path in sorted((root / package).rglob("*.py")):
            module = ".".join(path.relative_to(root).with_suffix("").parts).removesuffix(".__init__")
            me = _part(module)
            for node in ast.walk(_parsed(path)):
                if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    targets = [node.module] if node.module != "daq" else [
                        f"daq.{a.name}" if (root / "daq" / a.name).exists() or (root / "daq" / f"{a.name}.py").exists()
                        else "daq" for a in node.names]
                elif isinstance(node, ast.Import):
                    targets = [a.name for a in node.names]
                else:
                    continue
                for target in targets:
                    if target == "daq" or (target.startswith("daq.") and ".".join(target.split(".")[:2]) in BASICS):
                        part = "basics"
                    else:
                        part = _part(target)
                    if part is not None and part != me and part not in MAY_IMPORT[me]:
                        wrong.append(f"{path.relative_to(root)}:{node.lineno} ({me}) imports {target} ({part})")
    assert not wrong, "imports against the layering:\n" + "\n".join(wrong)


@functools.cache
def _import_graph() -> dict[str, set[str]]:
    """Each project module and the project modules its import statements name: every
    statement, in functions and under ``TYPE_CHECKING`` too (a deferred import is still a
    dependency).  Built once; the tests that read it do not change it."""
    root = Path(__file__).resolve().parents[1]
    modules: dict[str, Path] = {}
    for package in ("armcal", "calibrate", "daq", "firmware_sim"):
        for path in sorted((root / package).rglob("*.py")):
            modules[".".join(path.relative_to(root).with_suffix("").parts).removesuffix(".__init__")] = path
    graph: dict[str, set[str]] = {}
    for module, path in modules.items():
        is_package = path.name == "__init__.py"
        edges = graph.setdefault(module, set())
        for node in ast.walk(_parsed(path)):
            if isinstance(node, ast.Import):
                edges.update(a.name for a in node.names if a.name in modules)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the module's own package upwards
                    parts = module.split(".")[: len(module.split(".")) - node.level + is_package]
                    base = ".".join([*parts, *([base] if base else [])])
                for a in node.names:  # "from pkg import submodule" depends on the submodule
                    target = f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                    if target in modules and target != module:
                        edges.add(target)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_module_imports_itself_through_others():
    graph = _import_graph()
    assert graph.get("daq.cli.capture_session")  # the graph is read
    cycles = _cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_only_the_web_command_imports_the_web_console():
    """daq/web/ is a client of the daemon at the top of the tree: one command module serves it."""
    importers = {m for m, edges in _import_graph().items() if not (m == "daq.web" or m.startswith("daq.web."))
                 and any(e == "daq.web" or e.startswith("daq.web.") for e in edges)}
    assert importers == {"daq.cli.web_cmd"}


HEAVY = ("numpy", "scipy", "matplotlib", "sqlite_utils", "tqdm", "starlette", "uvicorn", "prompt_toolkit",
         "pydantic", "serial")
"""What a command imports only when it runs: the parser, ``--version`` and every ``--help`` take none."""
FITTING = ("scipy", "matplotlib", "tqdm", "starlette", "uvicorn", "prompt_toolkit", "calibrate.fit",
           "calibrate.gof", "calibrate.solvers", "daq.nightly", "firmware_sim.board")
"""What neither the daemon nor ``status`` imports: the fits, the reports, the console, the simulated board."""

_STARTUP = r"""
import contextlib, io, json, sys
from daq.cli import build_parser, main

def loaded(names):
    return sorted(m for m in sys.modules if any(m == n or m.startswith(n + ".") for n in names))

names, seen = json.loads(sys.argv[1]), {}
parser = build_parser()
commands = sorted(parser._subparsers._group_actions[0].choices)
with contextlib.redirect_stdout(io.StringIO()) as out:
    for argv in (["--version"], ["--help"], *([c, "--help"] for c in commands)):
        try:
            main(argv)
        except SystemExit as stop:
            assert stop.code == 0, (argv, stop.code)
assert out.getvalue().count("usage: armcal") == len(commands) + 1
seen["parser"] = loaded(names)
seen["commands"] = commands
for name, argv in (("status", ["status", "--socket", sys.argv[2] + "/armcal.sock"]),
                   ("serve", ["serve", "--port", sys.argv[2] + "/ttyACM0", "--socket", sys.argv[2] + "/armcal.sock",
                              "--db", sys.argv[2] + "/armcal.sqlite"])):
    seen[name + "_exit"] = main(argv)  # no daemon there, no board there: one line and an exit code
    if name == "status":  # and the text of a reply, as a daemon would send it, with a stale reading
        from daq.cli.daemon_cmds import format_status
        from daq.service.replies import StatusReply
        seen["status_text"] = format_status(StatusReply.model_validate({
            "daemon": {"pid": 1, "socket": "s", "db": "d", "uptime_s": 1.0, "clients": 0, "subscribers": 0,
                       "dropped_events": 0, "session_id": None, "operator": None, "capture_stopped": None},
            "board": {"port": "p", "connected": True, "last_reading_age_s": 20.0, "last_reading_stale": True},
            "poses": {"stored": 3, "session": 0, "calibration_possible": False, "calibration_reason": "few"},
            "calibration": None}))
    seen[name] = loaded(names)
print(json.dumps(seen))
"""


def test_commands_import_what_they_run_when_they_run(tmp_path):
    """``armcal --version`` and every ``--help`` load no numerics, no pydantic, no store; ``status`` and
    ``serve`` load neither the fits nor the reports (one interpreter, the commands in turn)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARMCAL_")}
    env["ARMCAL_SYSTEM_CONFIG"] = str(tmp_path / "no-such.toml")
    out = subprocess.run([sys.executable, "-c", _STARTUP, json.dumps(HEAVY + FITTING), str(tmp_path)],
                         capture_output=True, text=True, timeout=60, env=env, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    seen = json.loads(out.stdout)
    assert {"calibrate", "serve", "status", "web", "sim", "demo"} <= set(seen["commands"])
    assert seen["status_exit"] != 0 and seen["serve_exit"] == 78  # no daemon, no board: refused before any work
    assert "last reading STALE (20.0 s old)" in seen["status_text"]

    def of(names: tuple[str, ...], modules: list[str]) -> list[str]:
        return [m for m in modules if any(m == n or m.startswith(n + ".") for n in names)]

    assert of(HEAVY, seen["parser"]) == []
    assert of(FITTING, seen["status"]) == []
    assert {m.split(".")[0] for m in of(HEAVY, seen["status"])} == {"pydantic"}  # its messages: no numpy, no store
    assert of(FITTING, seen["serve"]) == []  # the daemon needs numpy, pydantic and the store: nothing more
