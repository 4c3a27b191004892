"""One architecture: the core (``ocp_toolbox/``) knows no problem and no backend; both plug in by entry points.

The core may not import ``solvers`` or ``problems`` (statically, or by an import string such
as ``"package.module:attr"`` pointing into them), nor name a registered backend or problem in
a string literal: what it runs comes from the registry, configs and entry points.
"""

from __future__ import annotations

import ast
import re
from importlib.metadata import entry_points
from pathlib import Path

import pytest

import ocp_toolbox as ot

CORE = Path(ot.__file__).resolve().parent
FORBIDDEN = ("solvers", "problems")
# "solvers.x.y:attr" anywhere in a string (an entry-point style reference into the two trees).
IMPORT_STRING = re.compile(r"\b(?:solvers|problems)\.[A-Za-z_][\w.]*:")


def tree_modules() -> set[str]:
    """Dotted names of every module and package under ``solvers/`` and ``problems/`` (e.g. ``solvers.lqr``)."""
    root = CORE.parent
    found = set()
    for top in FORBIDDEN:
        for path in (root / top).rglob("*.py"):
            parts = path.relative_to(root).with_suffix("").parts
            found.add(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    assert {"solvers.lqr", "problems.lipm"} <= found
    return found


def names_a_tree_module(text: str, modules: set[str]) -> bool:
    """``text`` starts with a module of the two trees ("solvers.lqr", "problems.lipm.reproduce", ...).

    Config keys such as ``"solvers.options"`` or ``"problems."`` start with the same words but name no module.
    """
    if not text.startswith(tuple(f"{p}." for p in FORBIDDEN)):
        return False
    head = re.match(r"[\w.]*", text).group(0).rstrip(".")
    parts = head.split(".")
    return any(".".join(parts[:k]) in modules for k in range(2, len(parts) + 1))


def core_files() -> list[Path]:
    files = sorted(CORE.rglob("*.py"))
    assert len(files) > 10  # the walk found the package, not an empty folder
    return files


def module_name(path: Path, root: Path = CORE) -> str:
    parts = path.relative_to(root.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, root: Path = CORE) -> list[tuple[int, str]]:
    """``(line, absolute module name)`` of each import in ``path`` (a module under ``root``), relative ones resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    name = module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.append((node.lineno, target))
            # ``from . import x`` imports the module ``package.x`` as well
            found += [(node.lineno, ".".join(filter(None, (target, alias.name)))) for alias in node.names]
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in (
            "import_module",
            "__import__",
        ):
            if node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                found.append((node.lineno, node.args[0].value))
    return found


def string_literals(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    return [
        (node.lineno, node.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant) and isinstance(node.value, str)
    ]


def is_forbidden_module(name: str) -> bool:
    return name.split(".")[0] in FORBIDDEN


def test_the_checks_catch_what_they_are_for(tmp_path):
    """The detectors themselves: each kind of violation in a throw-away module is found."""
    assert is_forbidden_module("solvers.lqr") and is_forbidden_module("problems") and not is_forbidden_module("ocp")
    modules = tree_modules()
    assert names_a_tree_module("solvers.lqr", modules) and names_a_tree_module("problems.lipm.reproduce x", modules)
    assert not names_a_tree_module("solvers.options", modules) and not names_a_tree_module("problems.", modules)
    assert IMPORT_STRING.search("problems.lipm:walking_ocp") and IMPORT_STRING.search("use solvers.lqr:LQRSolver")
    assert not IMPORT_STRING.search("problems.lipm.walking_ocp()") and not IMPORT_STRING.search("module:function")
    root = tmp_path / "ocp_toolbox"
    root.mkdir()
    probe = root / "probe.py"
    probe.write_text(
        "import solvers.lqr\nfrom problems import lipm\nfrom .. import problems\nfrom . import registry\n"
        "import importlib\nimportlib.import_module('solvers.fbsde')\nX = 'problems.pendulum:swing_up_ocp'\n"
    )
    modules = [m for _, m in imported_modules(probe, root)]
    assert {"solvers.lqr", "problems.lipm", "solvers.fbsde", "ocp_toolbox.registry"} <= set(modules)
    assert modules.count("problems") == 2  # ``from problems import`` and ``from .. import problems`` (above the core)
    assert [s for _, s in string_literals(probe) if IMPORT_STRING.search(s)] == ["problems.pendulum:swing_up_ocp"]


@pytest.mark.parametrize("path", core_files(), ids=lambda p: p.name)
def test_core_module_imports_no_solver_and_no_problem(path):
    bad = [(line, name) for line, name in imported_modules(path) if is_forbidden_module(name)]
    assert not bad, (
        f"{path.name} imports {bad}; find backends and problems through ocp_toolbox.contract.plugins instead"
    )


@pytest.mark.parametrize("path", core_files(), ids=lambda p: p.name)
def test_core_module_holds_no_import_string_into_solvers_or_problems(path):
    modules = tree_modules()
    bad = [
        (line, text[:80])
        for line, text in string_literals(path)
        if names_a_tree_module(text, modules) or IMPORT_STRING.search(text)
    ]
    assert not bad, f"{path.name} refers to {bad}; register the target as an entry point instead"


def test_core_names_no_registered_backend_or_problem():
    registered = set(ot.available_solvers()) | set(ot.available_problems())
    declared = {
        ep.name for group in ("ocp_toolbox.solvers", "ocp_toolbox.problems") for ep in entry_points(group=group)
    }
    assert {"lqr", "lipm"} <= declared  # the names checked are the real ones
    names = registered | declared
    bad = [(path.name, line, text) for path in core_files() for line, text in string_literals(path) if text in names]
    assert not bad, f"the core names backends/problems {bad}; take them from configs or entry points"


def test_available_problems_lists_the_registered_ones():
    declared = sorted(ep.name for ep in entry_points(group="ocp_toolbox.problems"))
    names = ot.available_problems()
    assert names == sorted(names) and set(declared) <= set(names)
    assert {"lipm", "pendulum", "cartpole-stabilization", "cartpole-swing-up", "point-mass-wall"} <= set(names)


@pytest.mark.parametrize("name", ot.available_problems())
def test_every_registered_problem_builds_and_has_a_fingerprint(name):
    ocp = ot.make_problem(name)
    assert isinstance(ocp, ot.OCP)
    fingerprint = ocp.fingerprint()
    assert isinstance(fingerprint, str) and fingerprint
    # The name builds what its factory builds: the same problem, by identity.
    assert ot.problem_factory(name)().fingerprint() == fingerprint


def test_make_problem_takes_the_factory_keywords_and_references():
    factory = ot.problem_factory("lipm")
    assert ot.make_problem("lipm", cop_limit=0.15).fingerprint() == factory(cop_limit=0.15).fingerprint()
    reference = f"{factory.__module__}:{factory.__qualname__}"
    assert ot.make_problem(reference, cop_limit=0.15).fingerprint() == factory(cop_limit=0.15).fingerprint()


def test_unknown_problem_lists_the_names_and_suggests_the_closest():
    with pytest.raises(ot.UnknownProblemError) as info:
        ot.make_problem("lipmm")
    message = str(info.value)
    assert "Did you mean 'lipm'?" in message and all(n in message for n in ot.available_problems())
    assert isinstance(info.value, ot.OCPToolboxError)
    with pytest.raises(ot.UnknownProblemError, match="cannot be loaded"):
        ot.make_problem("no_such_package.module:factory")


def test_bad_problem_keyword_names_the_factory_keywords():
    import inspect

    factory = ot.problem_factory("point-mass-wall")
    keywords = list(inspect.signature(factory).parameters)
    with pytest.raises(ot.ProblemDefinitionError) as info:
        ot.make_problem("point-mass-wall", wal=2.0)
    message = str(info.value)
    assert "'wal'" in message and "Did you mean 'wall'?" in message and all(k in message for k in keywords)


def test_a_problem_registered_in_process_is_found_by_name():
    from ocp_toolbox.contract import registry

    base = ot.problem_factory("point-mass-wall")

    def near_wall(**kw):
        return base(wall=0.5, **kw)

    ot.register_problem(near_wall, "near-wall")
    try:
        assert "near-wall" in ot.available_problems()
        assert ot.make_problem("near-wall").h_ub[0] == pytest.approx(0.5)
    finally:
        registry._registered_problems.pop("near-wall")
    assert "near-wall" not in ot.available_problems()


# ---------------------------------------------------------------------------------------- layers
#: The core's layers (folders of ``ocp_toolbox/``; ``errors`` and ``progress`` are root modules, ``api``
#: the package's ``__init__`` and ``__main__``) and the layers each may import. The modelling kernel
#: imports only the errors; the lab and the package API may import every layer.
LAYER_IMPORTS: dict[str, set[str]] = {
    "errors": set(),
    "progress": {"errors"},
    "model": {"errors"},
    "lq": {"model", "errors"},
    "contract": {"model", "errors"},
    "harness": {"contract", "model", "errors", "progress"},
    "lab": {"harness", "contract", "lq", "model", "errors", "progress", "api"},
    "api": {"lab", "harness", "contract", "lq", "model", "errors", "progress"},
}
LAYER_FOLDERS = {"model", "lq", "contract", "harness", "lab"}


def layer_of(module: str) -> str:
    """The layer of a core module name (``ocp_toolbox.model.problem`` -> ``model``)."""
    parts = module.split(".")
    assert parts[0] == "ocp_toolbox", module
    if len(parts) == 1 or parts[1] in ("__init__", "__main__"):
        return "api"
    if parts[1] in LAYER_FOLDERS or parts[1] in ("errors", "progress"):
        return parts[1]
    raise AssertionError(f"{module} is in no layer; put it in one of {sorted(LAYER_FOLDERS)}, or errors/progress")


def package_modules(root: Path) -> dict[str, Path]:
    """Every module of the package at ``root`` by dotted name (packages by their ``__init__``)."""
    return {module_name(path, root): path for path in sorted(root.rglob("*.py"))}


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the modules of the same package it imports (anywhere in the file: function-local and
    ``TYPE_CHECKING`` imports count too)."""
    modules = package_modules(root)
    graph = {}
    for name, path in modules.items():
        graph[name] = {m for _, m in imported_modules(path, root) if m in modules and m != name}
    return graph


def layer_violations(root: Path) -> list[str]:
    """``module imports target (layer -> layer)`` for every import the table of :data:`LAYER_IMPORTS` forbids."""
    bad = []
    for name, targets in import_graph(root).items():
        for target in sorted(targets):
            src, dst = layer_of(name), layer_of(target)
            if src != dst and dst not in LAYER_IMPORTS[src] and not (src == "api" and dst == "api"):
                bad.append(f"{name} imports {target} ({src} -> {dst})")
    return bad


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every cycle of the graph, each once, as its modules in order (a cycle of two: modules importing each other)."""
    cycles, seen = [], set()

    def visit(node: str, path: list[str]) -> None:
        for nxt in sorted(graph.get(node, ())):
            if nxt == path[0]:
                key = frozenset(path)
                if key not in seen:
                    seen.add(key)
                    cycles.append([*path, nxt])
            elif nxt not in path and nxt > path[0]:  # each cycle found from its smallest module only
                visit(nxt, [*path, nxt])

    for start in sorted(graph):
        visit(start, [start])
    return cycles


def test_the_layer_checks_catch_what_they_are_for(tmp_path):
    """A throw-away package: a kernel module importing the harness, and two modules importing each other."""
    root = tmp_path / "ocp_toolbox"
    for folder in ("model", "harness", "contract"):
        (root / folder).mkdir(parents=True)
        (root / folder / "__init__.py").write_text("")
    (root / "__init__.py").write_text("")
    (root / "errors.py").write_text("")
    (root / "model" / "problem.py").write_text("from ..errors import X\nfrom ..harness.simulation import simulate\n")
    (root / "harness" / "simulation.py").write_text("from ..model.problem import OCP\nfrom ..contract import solver\n")
    (root / "contract" / "solver.py").write_text("def f():\n    from ..harness import simulation\n")
    assert layer_violations(root) == [
        "ocp_toolbox.contract.solver imports ocp_toolbox.harness (contract -> harness)",
        "ocp_toolbox.contract.solver imports ocp_toolbox.harness.simulation (contract -> harness)",
        "ocp_toolbox.model.problem imports ocp_toolbox.harness.simulation (model -> harness)",
    ]
    cycles = {tuple(c) for c in import_cycles(import_graph(root))}
    assert cycles == {
        ("ocp_toolbox.contract.solver", "ocp_toolbox.harness.simulation", "ocp_toolbox.contract.solver"),
        ("ocp_toolbox.harness.simulation", "ocp_toolbox.model.problem", "ocp_toolbox.harness.simulation"),
    }
    assert import_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]
    assert import_cycles({"a": {"b"}, "b": set()}) == []


def test_every_core_module_is_in_a_layer():
    for name in package_modules(CORE):
        assert layer_of(name) in LAYER_IMPORTS


def test_the_core_imports_follow_the_layer_table():
    assert layer_violations(CORE) == []


@pytest.mark.parametrize("package", ["ocp_toolbox", "solvers", "problems"])
def test_no_two_modules_import_each_other(package):
    cycles = import_cycles(import_graph(CORE.parent / package))
    assert not cycles, "import cycles (break each by moving what both need into a module of its own): " + "; ".join(
        " -> ".join(c) for c in cycles
    )
