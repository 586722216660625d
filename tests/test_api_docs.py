"""The API reference (``make docs``: ``docs/build_api.py``, pdoc) builds, shows the public names
with their docstrings, and every name the package root exports has a docstring.

The build imports every public part once (torch, transformers, torchrl): ~10 s of CPU here.
"""

from __future__ import annotations

import ast
import html
import importlib.util
import inspect
import re
from pathlib import Path

import pytest

import torchrl_lamo

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "torchrl_lamo"

# page -> names whose docstrings the reference must show there
KEY_NAMES = {
    "torchrl_lamo.html": ["LaMoActor", "LaMoConfig", "LaMoLoss", "LaMoNetwork", "LaMoInferenceWrapper",
                          "load_backbone", "make_probabilistic_actor"],
    "torchrl_lamo/datasets.html": ["LaMoReplayBuffer"],
    "torchrl_lamo/evaluation.html": ["Evaluator"],
    "torchrl_lamo/sweep.html": ["load_grid", "load_method_table"],
}


def _build_api():
    spec = importlib.util.spec_from_file_location("build_api_for_test", REPO / "docs" / "build_api.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    pytest.importorskip("pdoc")
    out = tmp_path_factory.mktemp("api")
    with _quiet():
        _build_api().build(out)
    return out


class _quiet:
    """pdoc warns about type annotations it cannot evaluate (torchrl's private key classes); not ours to fix."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", UserWarning)

    def __exit__(self, *exc):
        self._w.__exit__(*exc)


def _text(fragment: str) -> str:
    return re.sub(r"\s+", " ", html.unescape(re.sub(r"<[^>]+>", " ", fragment))).strip()


def _section_docstring(page: str, name: str) -> str:
    """The rendered docstring of ``name``'s section on ``page`` ('' when it has none)."""
    m = re.search(rf'<section id="{re.escape(name)}">(.*?)</section>', page, re.S)
    assert m, f"{name} has no section on the page"
    doc = re.search(r'<div class="docstring">(.*?)</div>', m.group(1), re.S)
    return _text(doc.group(1)) if doc else ""


def _plain_words(docstring: str, n: int = 4) -> str:
    """The first ``n`` words of a docstring's first line, up to its first markup character."""
    first = inspect.cleandoc(docstring).splitlines()[0]
    plain = re.split(r"[`:*(\[]", first)[0].split()
    return " ".join(plain[:n])


def test_the_public_parts_are_documented_and_the_private_ones_are_not(reference):
    pages = {p.relative_to(reference).as_posix() for p in reference.rglob("*.html")}
    for part in ("modules", "objectives", "datasets", "data_making", "evaluation", "trainer", "sweep", "envs", "utils"):
        assert f"torchrl_lamo/{part}.html" in pages
    assert not [p for p in pages if re.search(r"/_[a-z]", p)], "a private module was documented"
    assert "index.html" in pages


@pytest.mark.parametrize("page, names", KEY_NAMES.items(), ids=list(KEY_NAMES))
def test_key_names_appear_with_their_docstrings(reference, page, names):
    text = (reference / page).read_text()
    module = importlib.import_module(page[:-5].replace("/", "."))
    for name in names:
        shown = _section_docstring(text, name)
        words = _plain_words(getattr(module, name).__doc__)
        assert len(words.split()) >= 2 and words in shown, f"{page}: {name}: {words!r} not in {shown[:200]!r}"


# ---------------------------------------------------------------------- docstrings of __all__
def _value_docstrings() -> dict[str, str]:
    """Top-level names assigned with a docstring right after them (pdoc's variable docstrings)."""
    found: dict[str, str] = {}
    for path in PACKAGE.rglob("*.py"):
        body = ast.parse(path.read_text()).body
        for stmt, nxt in zip(body, body[1:]):
            targets = stmt.targets if isinstance(stmt, ast.Assign) else [stmt.target] if isinstance(
                stmt, ast.AnnAssign) else []
            if (isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)
                    and nxt.value.value.strip()):
                for t in targets:
                    if isinstance(t, ast.Name):
                        found.setdefault(t.id, nxt.value.value)
    return found


def undocumented(module, values: dict[str, str]) -> list[str]:
    """Names of ``module.__all__`` without a docstring of their own (a class's or a function's, or,
    for a value, the string literal after its assignment)."""
    missing = []
    for name in module.__all__:
        obj = getattr(module, name)
        if inspect.isclass(obj):
            doc = obj.__dict__.get("__doc__")
        elif inspect.isroutine(obj) or inspect.ismodule(obj):
            doc = obj.__doc__
        else:
            doc = values.get(name)
        if not (doc or "").strip():
            missing.append(name)
    return missing


def test_every_name_the_package_exports_has_a_docstring():
    assert undocumented(torchrl_lamo, _value_docstrings()) == []


def test_the_docstring_check_finds_a_missing_one():
    import types

    fake = types.ModuleType("fake")

    class Documented:
        """Has one."""

    class Bare(Documented):  # inherits a docstring: not its own
        pass

    def bare():
        pass

    fake.Documented, fake.Bare, fake.bare, fake.LIMIT, fake.NAME = Documented, Bare, bare, 3, "x"
    fake.__all__ = ["Documented", "Bare", "bare", "LIMIT", "NAME"]
    assert undocumented(fake, {"NAME": "The name."}) == ["Bare", "bare", "LIMIT"]
