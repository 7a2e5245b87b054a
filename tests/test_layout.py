"""The package's shape: imports run one way (down), in-package imports sit at the top of each file."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "jaxadapter"


def _modules() -> dict[str, Path]:
    mods = {}
    for f in PKG.rglob("*.py"):
        parts = f.relative_to(PKG.parent).with_suffix("").parts
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return mods


def _targets(mods, cur: str, node) -> set[str]:
    """Package modules an import statement of module ``cur`` loads (the package ``__init__`` included)."""
    if isinstance(node, ast.ImportFrom):
        base = cur.split(".")
        keep = len(base) - node.level + (1 if mods[cur].name == "__init__.py" else 0) if node.level else 0
        mod = ".".join(base[:keep] + ([node.module] if node.module else [])) if node.level else node.module or ""
        names = [mod] + [f"{mod}.{a.name}" for a in node.names]
    else:
        names = [a.name for a in node.names]
    out = set()
    for n in names:
        while n and n not in mods:
            n = n.rpartition(".")[0]
        if n and n != cur and not cur.startswith(n + "."):
            out.add(n)
    return out


def _edges():
    mods = _modules()
    edges, nested = {m: set() for m in mods}, []
    for m, f in mods.items():
        tree = ast.parse(f.read_text())
        top = {id(n) for n in tree.body}
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                t = _targets(mods, m, node)
                edges[m] |= t
                if t and id(node) not in top:
                    nested.append(f"{f.relative_to(PKG.parent)}:{node.lineno}")
    return edges, nested


def test_no_import_cycles():
    edges, _ = _edges()

    def reach(a):
        seen, todo = set(), [a]
        while todo:
            for w in edges[todo.pop()] - seen:
                seen.add(w)
                todo.append(w)
        return seen

    cycles = sorted({tuple(sorted((a, b))) for a in edges for b in edges[a] if a in reach(b)})
    assert cycles == [], f"imports that run both ways: {cycles}"
    assert "jaxadapter.backbones.vpt" in reach("jaxadapter.data.extract")  # the check sees real edges


def test_in_package_imports_are_at_the_top():
    _, nested = _edges()
    assert nested == [], f"in-package imports inside functions: {nested}"


def test_leaves_import_nothing_of_ours():
    edges, _ = _edges()
    for leaf in ("jaxadapter.errors", "jaxadapter.utils", "jaxadapter.args"):
        assert edges[leaf] == set(), f"{leaf} imports {edges[leaf]}"


def test_no_long_functions_outside_the_model_ports():
    """A reader can follow every function; the backbones port their references' layer-by-layer structure."""
    long = []
    for f in PKG.rglob("*.py"):
        if f.parent.name == "backbones":
            continue
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno + 1 > 90:
                long.append(f"{f.relative_to(PKG.parent)}:{node.lineno} {node.name}")
    assert long == [], f"functions over 90 lines: {long}"
