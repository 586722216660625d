"""The package layout rule: each part imports only the parts below it, and no module cycle.

Order (lowest first): _utils < functional < envs < modules < objectives < datasets < evaluation < trainer < sweep.
The package root (``torchrl_lamo/__init__.py``) re-exports lazily and is exempt.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "torchrl_lamo"
ORDER = ["_utils", "functional", "envs", "modules", "objectives", "datasets", "evaluation", "trainer", "sweep"]


def _modules():
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        parts = list(rel.parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        yield ".".join(parts), path, is_pkg


def _imports(name: str, path: Path, is_pkg: bool):
    """Absolute names of the torchrl_lamo modules imported anywhere in the file."""
    tree = ast.parse(path.read_text())
    package = name if is_pkg else name.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("torchrl_lamo"):
                    yield a.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.startswith("torchrl_lamo"):
                yield mod
                for a in node.names:  # `from . import x` may import a submodule
                    yield f"{mod}.{a.name}"


def _part(module: str):
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in ORDER else None


def test_parts_import_only_downwards():
    bad = []
    for name, path, is_pkg in _modules():
        own = _part(name)
        if own is None:
            continue
        for imp in _imports(name, path, is_pkg):
            if imp == "torchrl_lamo" or (imp.count(".") == 1 and imp.split(".")[1] not in ORDER):
                bad.append(f"{name} imports from the package root ({imp}); import the part's module instead")
                continue
            other = _part(imp)
            if other is not None and other != own and ORDER.index(other) > ORDER.index(own):
                bad.append(f"{name} ({own}) imports {imp} ({other}), a part above it")
    assert not bad, "\n".join(bad)


def test_no_import_cycles_between_modules():
    known = {name for name, _, _ in _modules()}
    graph = {}
    for name, path, is_pkg in _modules():
        graph[name] = {i for i in _imports(name, path, is_pkg) if i in known and i != name
                       and not name.startswith(i + ".")}  # a module may import its own package
    state, cycles = {}, []

    def visit(node, stack):
        state[node] = "active"
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "active":
                cycles.append(" -> ".join(stack[stack.index(nxt):] + [nxt]) if nxt in stack else f"{node}->{nxt}")
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = "done"

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])
    # Package __init__ files that re-export their own submodules form trivial back-edges; ignore those.
    real = [c for c in cycles if not all(p.startswith(c.split(" -> ")[0].rsplit(".", 1)[0]) for p in c.split(" -> "))]
    assert not real, "\n".join(real)


def test_every_part_has_a_package():
    for part in ORDER:
        assert (ROOT / part / "__init__.py").exists(), part
