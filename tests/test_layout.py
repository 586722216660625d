"""The package layout rule: each part imports only the parts below it, and no file imports
itself through other files (no cycle, function-level imports included).

Order (lowest first):
_utils < functional < envs < modules < objectives < datasets < data_making < evaluation < trainer < sweep.
``datasets`` reads data; ``data_making`` (behaviour policies, controllers, generation) makes it
and sits above the reader, so reading never generates. The package root
(``torchrl_lamo/__init__.py``) re-exports lazily and is exempt; a part's ``__main__.py`` is an
entry point that nothing imports, so it may call any part (``python -m torchrl_lamo.datasets``
runs the making part's command line).
Outside the package (examples, benchmarks, the code blocks of the docs) only public names are
imported: no ``torchrl_lamo._utils`` (its public home is ``torchrl_lamo.utils``), no ``_name``.
"""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "torchrl_lamo"
ORDER = ["_utils", "functional", "envs", "modules", "objectives", "datasets", "data_making", "evaluation", "trainer",
         "sweep"]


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
        if own is None or name.endswith(".__main__"):
            continue
        for imp in _imports(name, path, is_pkg):
            if imp == "torchrl_lamo" or (imp.count(".") == 1 and imp.split(".")[1] not in ORDER):
                bad.append(f"{name} imports from the package root ({imp}); import the part's module instead")
                continue
            other = _part(imp)
            if other is not None and other != own and ORDER.index(other) > ORDER.index(own):
                bad.append(f"{name} ({own}) imports {imp} ({other}), a part above it")
    assert not bad, "\n".join(bad)


def _import_graph() -> dict[str, set[str]]:
    """File-level import graph of the package: module -> the package modules it imports.

    Every import counts, at any depth of the file (function-level imports run too, and a cycle
    that only closes at call time is still a cycle between the files). Importing ``a.b.c`` runs
    ``a/__init__.py`` and ``a/b/__init__.py`` first, so those are edges too, except a module's
    own enclosing packages (they are already running when it is imported).
    """
    known = {name for name, _, _ in _modules()}
    graph = {}
    for name, path, is_pkg in _modules():
        edges = set()
        for imp in _imports(name, path, is_pkg):
            parts = imp.split(".")
            for k in range(1, len(parts) + 1):
                target = ".".join(parts[:k])
                enclosing = name == target or name.startswith(target + ".")
                if target in known and not enclosing:
                    edges.add(target)
        graph[name] = edges
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, on_stack, stack, found = {}, {}, set(), [], []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycles_between_files():
    cycles = _cycles(_import_graph())
    assert not cycles, "import cycles between files:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_the_cycle_check_sees_function_level_and_package_edges():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]
    g = _import_graph()
    # a function-level import: ensure_dataset asks the generator (imported at module level), and
    # the trainer's data module reaches the making part through the package __init__ as well
    assert "torchrl_lamo.data_making.generate" in g["torchrl_lamo.data_making.ensure"]
    assert "torchrl_lamo.datasets" in g["torchrl_lamo.data_making.generate"]  # the reader's __init__ runs first
    assert "torchrl_lamo.data_making.atari_controllers" in g["torchrl_lamo.data_making.generate"]  # in a function


def test_reading_never_imports_making():
    """``datasets`` finds, loads and samples data; it never generates. Its modules import the
    making part neither by statement (the layering above) nor by name (``importlib``), except the
    package's compatibility map of making names (``_FROM_DATA_MAKING`` in its ``__init__``) and
    the command-line entry point."""
    bad = []
    for path in sorted((ROOT / "datasets").glob("*.py")):
        src = path.read_text()
        if path.name == "__main__.py":
            continue
        if path.name == "__init__.py":
            assert src.count("torchrl_lamo.data_making\")") == 1 and "_FROM_DATA_MAKING" in src
            continue
        if "import_module(" in src or "__import__(" in src:
            bad.append(f"{path.name} imports a module by name")
        if "generate_dataset(" in src:
            bad.append(f"{path.name} calls the generator")
    assert not bad, "\n".join(bad)


TRAINER_PARTS = ("schedule", "step", "write_errors", "scalars", "signals", "divergence", "checkpointing",
                 "online_rollouts", "init_from")
TRAINER_COMPOSERS = ("loop", "online", "session")
# Calls that change process-wide state: a run makes them in OfflineSession.start(),
# OfflineTrainer.resume() and steps(), never while an object is being constructed.
GLOBAL_CALLS = ("manual_seed", "set_num_threads", "set_rng_state", "init_distributed", "signal", "seed")


def test_trainer_parts_sit_below_the_trainer():
    """Each one-job module of the trainer (schedule, step options, write errors, scalars,
    signals, divergence, checkpointing, the online collection step, the --init-from loading)
    imports none of the modules that compose them."""
    g = _import_graph()
    bad = [f"trainer.{part} imports {imp}" for part in TRAINER_PARTS
           for imp in g[f"torchrl_lamo.trainer.{part}"]
           if imp.rsplit(".", 1)[-1] in TRAINER_COMPOSERS and imp.startswith("torchrl_lamo.trainer.")]
    assert not bad, "\n".join(bad)



def test_what_a_config_validation_calls_loads_no_torch():
    """``online_lamo.py``'s ``Config.validate`` checks the budget (``OnlinePlan``) and the run
    folder (``check_offline_run``) before any work: those modules import torch on first use only,
    so a refused flag answers in about a second (as ``trainer.config`` does)."""
    import os
    import subprocess
    import sys

    code = ("import sys, torchrl_lamo.trainer.online_rollouts, torchrl_lamo.trainer.init_from; "
            "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert out.stdout.strip() == "[]", out.stdout + out.stderr

# trainer.config: one job per module, each importing only the ones before it (its __init__
# re-exports them all); module-level imports stay light, so a script's --help answers at once.
CONFIG_ORDER = ("values", "memory", "base", "saved", "presets", "parsing", "entry")
HEAVY = ("torch", "transformers", "yaml", "torchrl", "tensordict")


def test_config_modules_import_in_order_and_nothing_heavy_at_module_level():
    g = _import_graph()
    pkg = "torchrl_lamo.trainer.config"
    assert {m for m in g if m.startswith(pkg + ".")} == {f"{pkg}.{m}" for m in CONFIG_ORDER}
    bad = []
    for i, mod in enumerate(CONFIG_ORDER):
        for imp in g[f"{pkg}.{mod}"]:
            if imp.startswith(pkg + ".") and CONFIG_ORDER.index(imp.rsplit(".", 1)[1]) >= i:
                bad.append(f"config.{mod} imports {imp}, not a module before it")
        tree = ast.parse((ROOT / "trainer" / "config" / f"{mod}.py").read_text())
        for node in tree.body:  # module level only: functions import torch, transformers, yaml when called
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if isinstance(node, ast.ImportFrom) and not node.level else []
            bad += [f"config.{mod} imports {n} at module level" for n in names if n.split(".")[0] in HEAVY]
    assert not bad, "\n".join(bad)


def test_trainer_constructors_are_small_and_change_nothing_global():
    bad = []
    for path in sorted((ROOT / "trainer").rglob("*.py")):
        for cls in ast.walk(ast.parse(path.read_text())):
            if not isinstance(cls, ast.ClassDef):
                continue
            for fn in cls.body:
                if not (isinstance(fn, ast.FunctionDef) and fn.name == "__init__"):
                    continue
                a = fn.args
                n = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) - 1  # without self
                if n > 15 or a.kwarg is not None:
                    bad.append(f"{path.name}: {cls.name}.__init__ takes {n} arguments"
                               + (" and **kwargs" if a.kwarg else "") + "; group them (a dataclass)")
                for call in ast.walk(fn):
                    f = call.func if isinstance(call, ast.Call) else None
                    name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
                    if name in GLOBAL_CALLS:
                        bad.append(f"{path.name}: {cls.name}.__init__ calls {name}(): global state, not a constructor's")
    assert not bad, "\n".join(bad)


def test_every_part_has_a_package():
    for part in ORDER:
        assert (ROOT / part / "__init__.py").exists(), part


# ---------------------------------------------------------------------- users' side of the package
REPO = ROOT.parent
_CODE_BLOCK = re.compile(r"```[^\n]*\n(.*?)```", re.S)
_IMPORT_LINE = re.compile(r"(?:^|[;\s\"'])(?:from[ \t]+(torchrl_lamo[\w.]*)[ \t]+import[ \t]+(\([^)]*\)|[\w \t,*]+)"
                          r"|import[ \t]+(torchrl_lamo[\w.]*))")


def _private_parts(module: str, names=()) -> list[str]:
    parts = module.split(".")[1:]
    bad = [module] if any(p.startswith("_") for p in parts) else []
    return bad + [f"{module}.{n}" for n in names if n.startswith("_")]


def _outside_imports():
    """``(file, module, names)`` of every torchrl_lamo import outside the package."""
    for folder in ("examples", "benchmarks"):
        for path in sorted((REPO / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom) and not node.level and (node.module or "").startswith("torchrl_lamo"):
                    yield path, node.module, [a.name for a in node.names]
                elif isinstance(node, ast.Import):
                    for a in node.names:
                        if a.name.startswith("torchrl_lamo"):
                            yield path, a.name, []
    docs = [*sorted((REPO / "docs").rglob("*.md")), REPO / "README.md", REPO / "CONTRIBUTING.md",
            REPO / "benchmarks" / "README.md"]
    for path in docs:
        if not path.exists():
            continue
        for block in _CODE_BLOCK.findall(path.read_text()):
            for m in _IMPORT_LINE.finditer(block):
                names = [n.strip(" ()") for n in (m.group(2) or "").replace("\n", ",").split(",")]
                yield path, m.group(1) or m.group(3), [n.split(" as ")[0].strip() for n in names if n.strip(" ()")]


def test_nothing_outside_the_package_imports_a_private_name():
    bad = [f"{path.relative_to(REPO)}: {name}" for path, module, names in _outside_imports()
           for name in _private_parts(module, names)]
    assert not bad, "import these through a public module (torchrl_lamo.utils for _utils):\n" + "\n".join(bad)


def test_the_private_import_check_sees_code_blocks():
    block = "```python\nfrom torchrl_lamo._utils.io import to_json\nfrom torchrl_lamo.modules.actor import _read_run\n```"
    found = [(m.group(1) or m.group(3), m.group(2)) for b in _CODE_BLOCK.findall(block) for m in _IMPORT_LINE.finditer(b)]
    assert [_private_parts(mod, [n.strip() for n in names.split(",")]) for mod, names in found] == [
        ["torchrl_lamo._utils.io"], ["torchrl_lamo.modules.actor._read_run"]]


# ---------------------------------------------------------------------- no checkout paths
# The library runs from an installed package: no string in its code names a path of a checkout's
# examples folder (a grid or its method table names the scripts, docs/sweeps.md). Docstrings and
# comments may say where a file lives in a checkout; code and messages may not rely on it.
_CHECKOUT_PATH = re.compile(r"(?<![\w.-])examples/")


def _docstrings(tree: ast.AST) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                ids.add(id(body[0].value))
    return ids


def _checkout_paths(source: str, where: str) -> list[str]:
    tree = ast.parse(source)
    docs = _docstrings(tree)
    return [f"{where}:{node.lineno}: {node.value[:80]!r}" for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs
            and _CHECKOUT_PATH.search(node.value)]


def test_the_library_names_no_checkout_path():
    found = [hit for _, path, _ in _modules() for hit in _checkout_paths(path.read_text(), str(path))]
    assert not found, "strings naming a checkout's examples/ folder (name the script in a grid instead):\n" + \
        "\n".join(found)


def test_the_checkout_path_check_sees_strings_and_f_strings_but_not_docstrings():
    src = ('"""Runs examples/offline_lamo.py."""\n'
           'SCRIPTS = {"lamo": "examples/offline_lamo.py"}\n'
           'def f(x):\n    """See examples/offline_bc.py."""\n    return f"python examples/{x}.py"\n'
           'OK = "my_examples/x.py and torchrl_lamo.examples/"\n')
    assert [h.split(":")[1] for h in _checkout_paths(src, "m")] == ["2", "5"]


# ---------------------------------------------------------------------- size limits
# No module over ~400 lines, no function over ~80, unless its docstring carries the reason: a
# paragraph starting "Long because" (CONTRIBUTING.md, "Style").
MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 80
_REASON = re.compile(r"(?:^|\n)\s*Long because \S+(?: \S+){4,}")  # a sentence, not a bare tag


def _oversized(source: str, where: str) -> list[str]:
    tree = ast.parse(source)
    out = []
    n = len(source.splitlines())
    if n > MAX_MODULE_LINES and not _REASON.search(ast.get_docstring(tree) or ""):
        out.append(f"{where}: {n} lines (> {MAX_MODULE_LINES})")
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            length = node.end_lineno - node.lineno + 1
            if length > MAX_FUNCTION_LINES and not _REASON.search(ast.get_docstring(node) or ""):
                out.append(f"{where}:{node.lineno}: {node.name}() {length} lines (> {MAX_FUNCTION_LINES})")
    return out


def test_no_module_or_function_is_long_without_a_reason():
    found = [hit for _, path, _ in _modules() for hit in _oversized(path.read_text(), str(path.relative_to(REPO)))]
    assert not found, ("too long without a 'Long because ...' paragraph in the docstring: split it, or write "
                       "why at its top:\n" + "\n".join(found))


def test_the_size_check_sees_long_modules_and_functions_and_reads_their_reasons():
    body = "".join(f"    x{i} = {i}\n" for i in range(MAX_FUNCTION_LINES))
    long_fn = f"def f():\n{body}"
    assert _oversized(long_fn, "m") == [f"m:1: f() {MAX_FUNCTION_LINES + 1} lines (> {MAX_FUNCTION_LINES})"]
    reasoned = f'def f():\n    """Does one thing.\n\n    Long because the table below is one value.\n    """\n{body}'
    assert _oversized(reasoned, "m") == []
    assert _oversized(f'def f():\n    """Long because."""\n{body}', "m") != []  # a tag is not a reason
    module = "".join(f"y{i} = {i}\n" for i in range(MAX_MODULE_LINES + 1))
    assert _oversized(module, "m") == [f"m: {MAX_MODULE_LINES + 1} lines (> {MAX_MODULE_LINES})"]
    assert _oversized('"""A module.\n\nLong because its table is one value, read whole."""\n' + module, "m") == []
