"""The values layered under a script's explicit flags, lowest first: its dataclass defaults, a
``--preset`` (a dict of field values, or a function of the task and ratio), an ``--ablation``,
then a ``--config FILE``; and the paper's per-task values that the ``paper`` presets read.
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any

from ..._utils.errors import UsageError
from .saved import load_config_file

__all__ = ["check_names", "layered_values", "paper_task_row", "paper_backbone"]


def check_names(known, presets: dict, ablations: dict | None) -> None:
    """``--ablation`` and ``--preset`` (as the first pass read them) must name one that exists."""
    if known.ablation is not None and known.ablation not in (ablations or {}):
        raise UsageError(f"--ablation {known.ablation}: choose one of {', '.join(sorted(ablations or {})) or 'none'}.")
    if known.preset is not None and known.preset not in presets:
        raise UsageError(f"--preset {known.preset}: choose one of {', '.join(sorted(presets))}.")


def layered_values(config_cls, presets: dict, known, default_preset, ablations: dict | None) -> dict[str, Any]:
    """The field values of the preset (``known.preset`` or ``default_preset``), the ablation and
    the ``--config`` file, each over the one before (``known``: the first pass over the flags)."""
    values: dict[str, Any] = {}
    preset = known.preset or (default_preset() if callable(default_preset) else default_preset)
    if preset is not None:
        bundle = presets[preset]
        if callable(bundle):  # a preset that depends on the task (the paper's per-task table)
            env = known.env or next(f.default for f in dataclasses.fields(config_cls) if f.name == "env")
            # ... and, for one taking a second argument, on the ratio (the paper's LM size per cell)
            bundle = bundle(env, known.ratio) if _takes_two(bundle) else bundle(env)
        values.update(bundle)
        values["preset"] = preset
    if known.ablation is not None:
        values.update(ablations[known.ablation])
        values["ablation"] = known.ablation
    if known.config:
        values.update(load_config_file(known.config, config_cls))
    return values


def _takes_two(fn) -> bool:
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return sum(p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) for p in params) >= 2


def paper_task_row(env: str, *names: str) -> dict[str, Any]:
    """The named values of the paper's task-table row for ``env`` (for a ``paper`` preset);
    an unknown env gives no values (validation reports it)."""
    from ...envs.tasks import get_task

    try:
        row = get_task(env).paper
    except ValueError:
        return {}
    return {n: getattr(row, n) for n in names}


def paper_backbone(env: str, ratio: float | None) -> str:
    """The paper's LM for ``env`` at ``ratio``: GPT-2 small, or GPT-2 medium in the cells where the
    paper used it (Kitchen complete 0.3, partial 1; :attr:`PaperHyperparameters.large_lm_ratios`)."""
    from ...envs.tasks import get_task

    try:
        return get_task(env).paper.backbone(ratio)
    except ValueError:
        return "gpt2"
