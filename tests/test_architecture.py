"""The house rules, read from the source with ``ast`` (nothing is imported or run):

- no import circle among the project's own modules (``shared``, ``ground``, ``companion``, ``sitl``);
- the layers: ``sitl -> companion, ground -> shared``; ``shared`` imports nothing above it and the
  two vehicles never import each other; no product package imports ``sitl``, ``benchmarks`` or
  ``tests``;
- the test-data generators (:data:`GENERATORS`) live outside the product and no product module
  (``shared``, ``ground``, ``companion``) imports them.

How imports are counted. Every ``import`` / ``from ... import`` statement of a module counts,
wherever it stands: at module level (also under a module-level ``if`` or ``try``, e.g. an optional
dependency) and inside a function or method (a lazy import). A lazy import defers *when* a module
is loaded (torch only for a ``.pt``, onnxruntime only when a detector is built, a sub-command's
libraries only when it runs); it does not change *what depends on what*, and a circle closed by a
lazy import is still a circle: neither module can be read, tested or moved without the other, and
it fails the first time someone hoists the import to the top. So a circle through a lazy import
fails this test too. The one exception is a block under ``if TYPE_CHECKING:`` (annotations only,
never executed); none exists today.

``from pkg import name`` counts as an import of ``pkg.name`` when that is a module of the project,
else of ``pkg`` (its ``__init__``); relative imports are resolved against the importing module.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("shared", "ground", "companion", "sitl")
OURS = PACKAGES + ("benchmarks", "tests")
MAY_IMPORT = {
    "shared": {"shared"},
    "ground": {"shared", "ground"},
    "companion": {"shared", "companion"},
    "sitl": {"shared", "ground", "companion", "sitl"},
}
"""Top-level package -> the project's packages it may import (``sitl -> companion, ground -> shared``)."""
PRODUCT = ("shared", "ground", "companion")
GENERATORS = ("sitl.synthetic_scenes", "sitl.synthetic_signs")
"""Test-data generators (synthetic street scenes for the scene database, a toy YOLO dataset for the
detector): tests and benchmarks use them, a vehicle never does."""


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _is_type_checking(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and (
        (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING")
        or (isinstance(node.test, ast.Attribute) and node.test.attr == "TYPE_CHECKING"))


def _import_nodes(tree: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement of the module, module level and lazy alike, except under
    ``if TYPE_CHECKING:``."""
    todo = [tree]
    while todo:
        node = todo.pop()
        if _is_type_checking(node):
            todo.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        todo.extend(ast.iter_child_nodes(node))


def _imported(module: str, is_package: bool, node: ast.Import | ast.ImportFrom, known) -> set[str]:
    """The project modules (and foreign top-level names of ours, e.g. ``benchmarks``) ``node`` imports."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        if node.level:
            base = module.split(".") if is_package else module.split(".")[:-1]
            base = base[:len(base) - (node.level - 1)]
            prefix = ".".join(base + ([node.module] if node.module else []))
        else:
            prefix = node.module or ""
        names = [f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in known else prefix for a in node.names]
    out = set()
    for name in names:
        if name.split(".")[0] not in OURS:
            continue
        while name not in known and "." in name:  # import a.b.c -> the deepest project module of it
            name = name.rsplit(".", 1)[0]
        out.add(name)
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (module-level and lazy imports; see the docstring)."""
    mods = _modules()
    graph = {}
    for name, path in mods.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        deps: set[str] = set()
        for node in _import_nodes(tree):
            deps |= _imported(name, path.name == "__init__.py", node, mods)
        deps.discard(name)
        graph[name] = deps
    return graph


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each as a closed path."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    comps: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return comps


def test_the_scan_sees_the_imports_it_must():
    """The scanner itself can fail: edges it must see, module level and lazy, are found."""
    g = import_graph()
    assert len(g) > 100
    assert "shared.detector.base" in g["shared.detector.torch_backend"]  # module level
    assert "shared.detector.torch_backend" in g["shared.detector.backends"]  # lazy, inside load_detector
    assert "sitl.survey" in g["sitl.aerial_survey"]
    assert "sitl.aerial_survey" in g["sitl.scenario"]  # lazy, inside generate_scenario


def test_the_circle_finder_finds_a_circle():
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _circles({"a": {"b"}, "b": set()}) == []


def test_the_circle_finder_finds_a_circle_injected_into_our_graph():
    """On the real graph: the two circles issue #23 named, put back as one edge each (a lazy import
    back up), are found and named, and so is one closed through the replay's modules."""
    g = import_graph()
    assert not _circles(g)
    g["sitl.aerial_survey"].add("sitl.scenario")
    g["shared.detector.torch_backend"].add("shared.detector.backends")
    g["sitl.replay_frames"].add("sitl.replay")  # replay -> replay_frames already: a circle of two
    assert _circles(g) == [["shared.detector.backends", "shared.detector.torch_backend"],
                           ["sitl.aerial_survey", "sitl.scenario"], ["sitl.replay", "sitl.replay_frames"]]


def test_no_import_circle_among_our_modules():
    circles = _circles(import_graph())
    assert not circles, ("import circles (lazy in-function imports count, see the module docstring): "
                         + "; ".join(" <-> ".join(c) for c in circles))


@pytest.mark.parametrize("package", PACKAGES)
def test_layers(package):
    """``sitl -> companion, ground -> shared``: nothing imports upwards or sideways."""
    bad = sorted(f"{m} imports {d}" for m, deps in import_graph().items() if m.split(".")[0] == package
                 for d in deps if d.split(".")[0] not in MAY_IMPORT[package])
    assert not bad, f"{package} may import only {sorted(MAY_IMPORT[package])}:\n" + "\n".join(bad)


def test_test_data_generators_stay_out_of_the_product():
    g = import_graph()
    for gen in GENERATORS:
        assert gen in g, f"{gen} is gone: update GENERATORS"
        assert gen.split(".")[0] not in PRODUCT
    stray = sorted(p.relative_to(ROOT).as_posix() for pkg in PRODUCT for p in (ROOT / pkg).rglob("synthetic*.py"))
    assert not stray, f"a generator inside the product package: {stray} (put it in sitl/)"
    bad = sorted(f"{m} imports {d}" for m, deps in g.items() if m.split(".")[0] in PRODUCT
                 for d in deps if d in GENERATORS)
    assert not bad, "product modules import test-data generators:\n" + "\n".join(bad)


PURE_MATH = tuple(m for m in _modules() if m.startswith("shared.geometry."))
"""``shared``'s pure math (docs/ARCHITECTURE.md, "What is inside shared/"): numbers in, numbers out."""
ESTIMATION = tuple(m for m in _modules() if m.startswith("shared.estimation."))
"""The filters and their measurement models: the pure math plus filterpy, nothing that talks to the world."""
FIELD_SETS = tuple(m for m in _modules() if m.startswith("shared.mavlink.")
                   and m not in ("shared.mavlink.link", "shared.mavlink.signing")) + ("shared.process.health",)
"""The MAVLink boundary's field sets and decoders: plain values in and out; pymavlink (the socket) only in
``shared.mavlink.link``."""
PURE_STDLIB = {"__future__", "math", "cmath", "dataclasses", "functools", "enum", "collections", "typing",
               "numbers", "itertools", "bisect", "operator", "abc"}
THIRD_PARTY_OK = {"numpy", "scipy", "pymap3d"}
PURE_RULES = {
    PURE_MATH: (PURE_STDLIB, THIRD_PARTY_OK, set(PURE_MATH)),
    ESTIMATION: (PURE_STDLIB | {"logging"}, THIRD_PARTY_OK | {"filterpy"}, set(PURE_MATH) | set(ESTIMATION)),
    FIELD_SETS: (PURE_STDLIB | {"logging"}, THIRD_PARTY_OK, set(PURE_MATH) | set(ESTIMATION) | set(FIELD_SETS)),
}
"""group -> (standard-library modules, third-party packages, project modules) it may import. No I/O library
(OpenCV, sockets, pymavlink, SQLite, files, subprocesses, threads, onnxruntime, torch, plotting) in any of them;
``logging`` only where a refusal must say why. The one exception below is named with its reason."""
PURE_EXCEPTIONS = {("shared.geometry.scene_fix_geometry", "cv2"): "cv2.decomposeHomographyMat, the homography's "
                                                           "decomposition (math, no I/O)"}


def _top_level_imports(path: Path) -> set[str]:
    """The top-level names of every module ``path`` imports (module level and lazy alike)."""
    names: set[str] = set()
    for node in _import_nodes(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif not node.level and node.module:
            names.add(node.module.split(".")[0])
    return names


def _pure_violations(tops: dict[str, set[str]], graph: dict[str, set[str]]) -> list[str]:
    """What breaks :data:`PURE_RULES`: ``tops`` = module -> the top-level names it imports,
    ``graph`` = module -> the project modules it imports."""
    bad = []
    for group, (stdlib, third, ours) in PURE_RULES.items():
        for m in group:
            for name in sorted(tops[m] - stdlib - third - set(OURS)):
                if (m, name) not in PURE_EXCEPTIONS:
                    bad.append(f"{m} imports {name}")
            bad += [f"{m} imports {d}" for d in sorted(graph[m]) if d not in ours]
    return bad


def test_the_pure_part_imports_no_io_library():
    """The pure math, the filters and the MAVLink field sets import no I/O library and nothing of the
    project outside their own and the lower groups; the rule itself catches an injected socket import
    and an injected import of the link."""
    mods, g = _modules(), import_graph()
    listed = {m for group in PURE_RULES for m in group}
    missing = sorted(m for m in listed if m not in mods)
    assert not missing, f"gone or moved, update the lists: {missing}"
    assert len(PURE_MATH) >= 13 and len(ESTIMATION) >= 6 and len(FIELD_SETS) >= 6, "the groups emptied"
    tops = {m: _top_level_imports(mods[m]) for m in listed}
    bad = _pure_violations(tops, g)
    assert not bad, "the pure part talks to the world (or reaches up):\n" + "\n".join(bad)
    # the rule can fail: a socket in the pure math, the link imported by a filter
    tops["shared.geometry.units"] = tops["shared.geometry.units"] | {"socket"}
    g2 = dict(g, **{"shared.estimation.ins_ekf": g["shared.estimation.ins_ekf"] | {"shared.mavlink.link"}})
    assert _pure_violations(tops, g2) == ["shared.geometry.units imports socket",
                                          "shared.estimation.ins_ekf imports shared.mavlink.link"]


SHARED_MAY_IMPORT = {
    "geometry": set(),
    "estimation": {"geometry"},
    "mavlink": {"geometry", "process.log_once"},
    "process": {"geometry", "mavlink.signing", "mavlink.autopilot_feed"},
    "scenedb": {"geometry", "process"},
    "detector": {"geometry", "process"},
}
"""``shared``'s sub-packages -> what of the others each may import (a sub-package, or one module of it),
as each one's ``__init__`` says."""


def test_shared_sub_packages_import_only_what_they_say():
    subs = sorted({m.split(".")[1] for m in _modules() if m.startswith("shared.") and m.count(".") >= 2})
    assert sorted(SHARED_MAY_IMPORT) == subs, f"a sub-package without a rule, or a rule without one: {subs}"
    bad = []
    for m, deps in import_graph().items():
        if not m.startswith("shared.") or m.count(".") < 2:
            continue
        sub = m.split(".")[1]
        for d in sorted(deps):
            rest = d.split(".", 1)[1] if d.startswith("shared.") and d != "shared" else None
            if rest is None or rest.split(".")[0] == sub:
                continue
            if rest.split(".")[0] not in SHARED_MAY_IMPORT[sub] and rest not in SHARED_MAY_IMPORT[sub]:
                bad.append(f"{m} imports {d}")
    assert not bad, "shared's sub-packages, against SHARED_MAY_IMPORT:\n" + "\n".join(bad)
