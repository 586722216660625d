"""The command line of a script built on :class:`~torchrl_lamo.trainer.config.BaseConfig`:
``transformers.HfArgumentParser`` over the config dataclass (every field a ``--flag``;
``Literal`` fields get ``choices``), with no abbreviated flags and one-line errors, over the
layered values of :mod:`.presets`, or, with ``--resume DIR``, over the run's saved config with
only session options free to change.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
from typing import Any

from ..._utils.cli_args import ArgumentParser, OneLineErrors
from ..._utils.errors import UsageError
from .presets import check_names, layered_values
from .saved import NOT_SAVED, SESSION_FIELDS, saved_config
from .values import checked_values, flag, show

__all__ = ["parse_config", "PRINT_CONFIG"]

PRINT_CONFIG = "--print-config"  # parse_config prints the config as JSON and exits 0 (not a field)
_PRINT_DEST = "print_config"


def parse_config(config_cls, presets: dict[str, dict], argv=None, *, description: str = "",
                 default_preset: str | None = None, ablations: dict[str, dict] | None = None):
    """Build ``config_cls`` from ``argv`` (see :mod:`torchrl_lamo.trainer.config`); returns the config.

    ``presets`` maps a name to a dict of field values, or to a callable ``env -> dict`` for
    presets that depend on the task (``--preset paper`` reads the paper's per-task table), or
    ``(env, ratio) -> dict`` for one that also depends on ``--ratio`` (``None`` when not given).
    ``default_preset`` may be a callable returning the name (evaluated once).
    ``ablations`` maps ``--ablation NAME`` to field values layered on the preset (so an
    ablation is one flag away from the method at any budget): defaults < preset < ablation
    < --config < explicit flags. The config class must have an ``ablation`` field.
    The config is validated (:meth:`BaseConfig.validate`) before it is returned."""
    from transformers import HfArgumentParser

    argv = list(sys.argv[1:] if argv is None else argv)
    known = _first_pass(argv)
    check_names(known, presets, ablations)
    parser = _hf_parser(HfArgumentParser)(config_cls, description=description)
    # Not a field: an action of this invocation, never saved, allowed with --resume.
    parser.add_argument(PRINT_CONFIG, action="store_true", dest=_PRINT_DEST,
                        help="print the resolved config (defaults < preset < --config < flags, or the run's "
                             "saved one with --resume) as one JSON object on stdout and exit 0, before any work")
    fields = {f.name for f in dataclasses.fields(config_cls)}
    if known.resume:
        saved = saved_config(known.resume)
        # --fsdp is how this invocation lays the model out over its processes (checkpoints hold
        # whole tensors either way), so a resume takes it from its own command line only.
        values = checked_values({k: v for k, v in saved.items() if k in fields and k not in NOT_SAVED
                                 and k != "fsdp"}, config_cls, f"--resume {known.resume} (its saved config)")
    else:
        values = layered_values(config_cls, presets, known, default_preset, ablations)
    parser.set_defaults(**values)
    ns = parser.parse_args(argv)
    if known.resume:
        _check_resume_keeps_the_run(parser, ns, known.resume, fields)
    cfg = config_cls(**{k: getattr(ns, k) for k in fields})
    cfg.validate()
    cfg.check_resources()
    if getattr(ns, _PRINT_DEST):
        print(json.dumps(cfg.to_dict(), default=str), flush=True)
        raise SystemExit(0)
    return cfg


def _first_pass(argv: list[str]):
    """The flags that choose the layers (``--preset``, ``--config``, ``--resume``, ``--ablation``)
    and the values a preset may depend on (``--env``, ``--ratio``), before the full parse.
    Never abbreviations: "--rat 0.5" must not quietly mean --ratio (nor, on a resume, slip past
    the guard); every parse error is one line."""
    pre = ArgumentParser(add_help=False)
    pre.add_argument("--preset", default=None)
    pre.add_argument("--config", default=None)
    pre.add_argument("--resume", default=None)
    pre.add_argument("--env", default=None)
    pre.add_argument("--ratio", type=float, default=None)
    pre.add_argument("--ablation", default=None)
    known, _ = pre.parse_known_args(argv)
    return known


def _check_resume_keeps_the_run(parser, ns, run_dir: str, fields: set[str]) -> None:
    """Compare what this command line makes of the config with what the run holds, field by field
    (whatever spelling set it: --x v, --x=v, --no-x), so only session options can differ between
    the steps before and after the resume."""
    held = parser.parse_args(["--resume", run_dir])
    bad = [k for k in sorted(fields) if k not in SESSION_FIELDS and k != "resume"
           and not _same(getattr(ns, k), getattr(held, k))]
    if bad:
        shown = ", ".join(f"{flag(k)} {show(getattr(ns, k))} (the run's: {show(getattr(held, k))})" for k in bad)
        raise UsageError(
            f"--resume {run_dir} continues that run with its own saved config; drop {shown} "
            f"(only {', '.join(flag(k) for k in SESSION_FIELDS)} may change).")


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b or (isinstance(a, (int, float)) and isinstance(b, (int, float))
                                              and not isinstance(a, bool) and not isinstance(b, bool) and a == b)


@functools.cache
def _hf_parser(base):
    """``HfArgumentParser`` without abbreviations and with one-line errors (a subclass made on
    first use: transformers is imported lazily)."""
    return type("OneLineHfArgumentParser", (OneLineErrors, base), {})
