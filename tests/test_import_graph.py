"""The import graph: no cycles anywhere, and imports between packages run one way.

Every ``import`` statement of every module counts, at module level or inside a function
(a lazy import is still a dependency), except those under ``if TYPE_CHECKING:``. A module
that imports a name from a package depends on that package's ``__init__``; a cycle is a
strongly connected component of two or more modules.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("rigs", "capture", "calibrate", "scene", "solve", "sim", "demo")

# who may import whom (docs/conventions.md, "Layout"): rigs ← capture; rigs ← calibrate ←
# scene ← solve; sim uses any stage; demo uses all and sim. capture reaches sim only to wire
# `--simulate`, in the one module named here.
ALLOWED = {
    "rigs": {"rigs"},
    "capture": {"rigs", "capture"},
    "calibrate": {"rigs", "calibrate"},
    "scene": {"rigs", "calibrate", "scene"},
    "solve": {"rigs", "calibrate", "scene", "solve"},
    "sim": {"rigs", "capture", "calibrate", "scene", "solve", "sim"},
    "demo": {"rigs", "capture", "calibrate", "scene", "solve", "sim", "demo"},
}
SIMULATE_WIRING = {"capture.session_cli"}


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")) if (ROOT / pkg).is_dir() else []:
            parts = list(p.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = p
    return mods


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _imports(mod: str, path: Path, mods: dict[str, Path]) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()

    def resolve(name: str) -> str | None:
        # the longest prefix of `name` that is one of our modules
        parts = name.split(".")
        while parts:
            cand = ".".join(parts)
            if cand in mods:
                return cand
            parts.pop()
        return None

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                for c in child.orelse:
                    visit(c)
                continue
            if isinstance(child, ast.Import):
                for a in child.names:
                    r = resolve(a.name)
                    if r:
                        out.add(r)
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[: len(base) - (child.level - 1)]
                    name = ".".join(base + ([child.module] if child.module else []))
                else:
                    name = child.module or ""
                for a in child.names:
                    r = resolve(f"{name}.{a.name}") if name else resolve(a.name)
                    if r:
                        out.add(r)
            visit(child)

    visit(tree)
    out.discard(mod)
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {m: _imports(m, p, mods) for m, p in mods.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    # Tarjan's strongly connected components, iteratively
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def test_the_walker_sees_lazy_and_relative_imports():
    g = _graph()
    assert "rigs.errors" in g["capture.errors"]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle_anywhere():
    cycles = _cycles(_graph())
    assert not cycles, "import cycles: " + "; ".join(" ⇄ ".join(c) for c in cycles)


def test_imports_between_packages_run_one_way():
    bad = []
    for mod, deps in _graph().items():
        pkg = mod.split(".")[0]
        for d in deps:
            dp = d.split(".")[0]
            if dp in ALLOWED[pkg]:
                continue
            if pkg == "capture" and dp == "sim" and mod in SIMULATE_WIRING:
                continue
            bad.append(f"{mod} imports {d}")
    assert not bad, "; ".join(sorted(bad))
