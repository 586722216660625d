"""``python -m torchrl_lamo.sweep._resolve``: the configs example scripts would run with, many at once.

Reads a JSON list of ``{"script": PATH, "argv": [...]}`` (or ``{"module": NAME, ...}``) on stdin; imports each script once by
path (as ``python SCRIPT`` would: its folder first on ``sys.path``, ``__name__`` not
``"__main__"``, so its ``cli(main)`` does not run), calls ``main(argv + ["--print-config"])``
(``parse_config`` prints the checked config and raises ``SystemExit(0)`` before any work) and
writes one JSON line per request, in order, to stdout:

    {"i": 0, "config": {...}, "defaults": {field: default, ...}}
    {"i": 1, "error": "one line"}

``defaults`` are the config dataclass's own field defaults (a field added after a record was
made matches when it holds its default). One process serves every script of a grid, so each
script and its imports load once, not once per cell. Anything else a script prints
goes to stderr; a script that does not stop at ``--print-config`` is an error (it was given a
throwaway ``--out``, so it cannot touch a real run folder).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import io
import json
import os
import sys
from pathlib import Path
from typing import Any



def _defaults(config_cls) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(config_cls):
        if f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            value = f.default_factory()  # type: ignore[misc]
        else:
            continue
        out[f.name] = json.loads(json.dumps(value, default=str))
    return out


def _load(script: str | None, index: int, module: str | None = None):
    """The script (or the installed ``module``) as a module, with its ``parse_config`` wrapped to
    remember the config class."""
    if module is not None:
        sys.path.insert(0, os.getcwd())  # as ``python -m`` in the trial's working folder
        with contextlib.redirect_stdout(sys.stderr):
            mod = importlib.import_module(module)
        script = module
    else:
        path = Path(script).resolve()
        sys.path.insert(0, str(path.parent))
        spec = importlib.util.spec_from_file_location(f"_sweep_resolved_script_{index}", path)
        if spec is None or spec.loader is None:
            raise ImportError(f"{script}: not a Python file")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod  # dataclasses look their module up there
        with contextlib.redirect_stdout(sys.stderr):
            spec.loader.exec_module(mod)
    if not callable(getattr(mod, "main", None)):
        raise ImportError(f"{script} has no main(argv)")
    seen: list = []
    real = getattr(mod, "parse_config", None)
    if callable(real):
        def parse_config(config_cls, *args, **kwargs):
            seen.append(config_cls)
            return real(config_cls, *args, **kwargs)

        mod.parse_config = parse_config  # main() looks the name up in its module at call time
    return mod, seen


def _one_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}".strip()


def resolve(requests: list[dict[str, Any]]) -> list[dict[str, Any]]:
    from torchrl_lamo._utils.errors import UsageError

    modules: dict[str, Any] = {}
    out = []
    for i, req in enumerate(requests):
        script, module, argv = req.get("script"), req.get("module"), list(req["argv"])
        key = f"-m {module}" if module else script
        try:
            if key not in modules:
                try:
                    modules[key] = _load(script, len(modules), module)
                except Exception as err:  # noqa: BLE001 - reported per request
                    modules[key] = err
            loaded = modules[key]
            if isinstance(loaded, BaseException):
                raise loaded
            mod, seen = loaded
            seen.clear()
            buf = io.StringIO()
            code: Any = "returned"
            with contextlib.redirect_stdout(buf):
                try:
                    mod.main([*argv, "--print-config"])
                except SystemExit as stop:
                    code = stop.code
            if code not in (0, None):
                raise RuntimeError(f"exited {code} at --print-config")
            if code == "returned":
                raise RuntimeError("ran without stopping at --print-config (does it use parse_config?)")
            lines = [ln for ln in buf.getvalue().splitlines() if ln.startswith("{")]
            config = json.loads(lines[-1]) if lines else None
            if not isinstance(config, dict):
                raise RuntimeError("printed no config at --print-config")
            out.append({"i": i, "config": config, "defaults": _defaults(seen[-1]) if seen else {}})
        except UsageError as err:
            out.append({"i": i, "error": str(err).strip().splitlines()[0] if str(err).strip() else "usage error"})
        except Exception as err:  # noqa: BLE001 - one line for the sweep; the script is the user's
            out.append({"i": i, "error": _one_line(err)})
    return out


def main() -> None:
    requests = json.loads(sys.stdin.read() or "[]")
    real_stdout = sys.stdout
    with contextlib.redirect_stdout(sys.stderr):
        results = resolve(requests)
    for rec in results:
        real_stdout.write(json.dumps(rec, default=str) + "\n")
    real_stdout.flush()


if __name__ == "__main__":
    main()
