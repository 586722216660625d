"""Build the API reference: HTML from the docstrings of the public API, by pdoc.

    python docs/build_api.py                 # into build/api/ (git ignores build/); open build/api/index.html
    python docs/build_api.py --out DIR

What it documents: the package root (``torchrl_lamo``: the names in its ``__all__``) and each
public part below it (every sub-package and module whose name does not start with ``_``; a part's
page lists the names in its ``__all__``). Private modules (``_utils``, ``_resolve``, ...) and
entry points (``__main__``) are left out. ``tests/test_api_docs.py`` builds it and checks it.
"""

from __future__ import annotations

import argparse
import pkgutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "build" / "api"


def public_modules() -> list[str]:
    """``torchrl_lamo`` and its public parts, as pdoc takes them (names, not paths)."""
    import torchrl_lamo

    found = ["torchrl_lamo"]
    for info in pkgutil.iter_modules(torchrl_lamo.__path__, "torchrl_lamo."):
        if not info.name.rsplit(".", 1)[-1].startswith("_"):
            found.append(info.name)
    return sorted(found)


def build(out: Path = DEFAULT_OUT) -> Path:
    """Write the HTML under ``out`` (``out/index.html`` first); returns ``out``."""
    import pdoc
    import pdoc.render

    pdoc.render.configure(docformat="restructuredtext", show_source=False,
                          footer_text="torchrl-lamo: built by docs/build_api.py")
    pdoc.pdoc(*public_modules(), output_directory=Path(out))
    return Path(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder of the HTML (default build/api)")
    args = p.parse_args(argv)
    out = build(args.out)
    print(f"API reference: {out / 'index.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
