"""The layers of docs/architecture.md, checked on the imports of every module (AST, every
import statement, including those inside functions)."""
from __future__ import annotations

import ast
import functools
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "nhgen"
GENERATED = Path(__file__).resolve().parent.parent / "generated"


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    me = _module_name(path)
    pkg = me if path.name == "__init__.py" else me.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[:len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out |= {f"{mod}.{a.name}" for a in node.names}   # `from . import project` names a module
    return out


def _unit(name: str) -> str | None:
    """nhgen.<unit>: a subpackage or a top-level module."""
    parts = name.split(".")
    if parts[0] != "nhgen" or len(parts) < 2:
        return None
    cand = PKG / parts[1]
    if cand.is_dir() or cand.with_suffix(".py").is_file():
        return parts[1]
    return None


@functools.lru_cache(maxsize=1)
def _graph() -> dict[str, frozenset[str]]:
    return {k: frozenset(v) for k, v in _build().items()}


def graph() -> dict[str, set[str]]:
    return {k: set(v) for k, v in _graph().items()}


def _build() -> dict[str, set[str]]:
    g: dict[str, set[str]] = {}
    for path in PKG.rglob("*.py"):
        if "templates" in path.parts or "examples" in path.parts:
            continue
        src = _unit(_module_name(path)) or "__init__"
        for imp in _imports(path):
            dst = _unit(imp)
            if dst and dst != src:
                g.setdefault(src, set()).add(dst)
    return g


def _reach(g, a) -> set[str]:
    seen, todo = set(), [a]
    while todo:
        for b in g.get(todo.pop(), ()):
            if b not in seen:
                seen.add(b)
                todo.append(b)
    return seen


def test_no_cycles_between_subpackages():
    g = graph()
    cycles = sorted(f"{a} <-> {b}" for a in g for b in g[a] if a < b and a in _reach(g, b))
    assert not cycles, cycles


def test_layer_directions():
    g = graph()
    forbidden = {
        "sim": {"symbolic", "codegen", "laws", "derive", "analysis"},
        "runtime": {"symbolic", "codegen", "laws", "model", "sim"},
        "symbolic": {"codegen", "derive", "runtime", "sim"},
        "model": {"symbolic", "codegen", "laws"},
        "spec": {m for m in g if m not in ("spec", "errors")},
        "codegen": {"symbolic", "model", "laws", "project", "sim", "runtime"},
        "toolchain": {"symbolic", "codegen", "sim", "model", "laws"},
    }
    bad = sorted(f"{a} -> {b}" for a, deny in forbidden.items() for b in _reach(g, a) & deny)
    assert not bad, bad


def test_runtime_and_sim_import_no_sympy_at_module_level():
    """The SymPy-free stages: no top-level `import sympy` in nhgen.runtime, nhgen.sim or nhgen.spec.manifest."""
    offenders = []
    for path in [*(PKG / "runtime").rglob("*.py"), *(PKG / "sim").rglob("*.py"), PKG / "spec" / "manifest.py"]:
        for node in ast.parse(path.read_text()).body:
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            if any(n == "sympy" or n.startswith("sympy.") for n in names):
                offenders.append(str(path.relative_to(PKG)))
    assert not offenders, offenders


def test_generated_code_does_not_import_nhgen():
    bad = []
    for path in GENERATED.rglob("*.py"):
        if any(m.split(".")[0] == "nhgen" for m in _imports_plain(path)):
            bad.append(str(path))
    assert not bad and list(GENERATED.rglob("*.py")), bad


def _imports_plain(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and not node.level:
            out.add(node.module or "")
    return out


def test_the_checker_sees_a_violation(tmp_path, monkeypatch):
    """The rules are not vacuous: a planted `sim -> symbolic` import is found."""
    g = graph()
    g.setdefault("sim", set()).add("symbolic")
    assert "symbolic" in _reach(g, "sim")
    assert "codegen" in _reach(graph(), "derive")          # a real edge the parser must see
    assert "spec" in _reach(graph(), "codegen")
