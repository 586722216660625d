"""Configs on disk: what a run saves (``config.yaml``, read back by ``--config FILE``), which
fields it leaves out, and which may change when ``--resume DIR`` continues it.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..._utils.errors import UsageError
from .values import checked_values

if TYPE_CHECKING:
    from .base import BaseConfig

__all__ = ["SESSION_FIELDS", "NOT_SAVED", "config_to_yaml", "load_config_file", "saved_config"]

# Options of one invocation, not of the run: they may change on --resume and are never replayed.
SESSION_FIELDS = ("device", "threads", "stop_after", "progress", "logger", "debug", "eval_workers",
                  "compile", "compile_mode", "compile_backend", "fsdp")
# How this invocation started, not what the run is: left out of the saved config.
NOT_SAVED = ("resume", "overwrite", "stop_after", "config")


def config_to_yaml(cfg: BaseConfig) -> str:
    """The run's config as YAML (what ``--config FILE`` reads back); session options left out."""
    import yaml

    values = {k: v for k, v in cfg.to_dict().items() if k not in NOT_SAVED}
    return "# torchrl_lamo run config: rerun with --config this-file --out NEW_DIR\n" + \
        yaml.safe_dump(values, sort_keys=False)


def load_config_file(path: str | os.PathLike, config_cls) -> dict[str, Any]:
    """Read a YAML (or JSON) config; unknown fields are an error naming them."""
    import yaml

    path = Path(path)
    try:
        values = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise UsageError(f"--config {path}: cannot read it ({err.strerror}).") from None
    except UnicodeDecodeError as err:
        raise UsageError(f"--config {path}: not a text file (byte {err.start} is not UTF-8); give a YAML "
                         "or JSON config such as a run's config.yaml.") from None
    except yaml.YAMLError as err:
        raise UsageError(f"--config {path}: not valid YAML ({str(err).splitlines()[0]}).") from None
    if not isinstance(values, dict):
        raise UsageError(f"--config {path}: expected a mapping of field: value.")
    fields = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(map(str, values)) - fields)
    if unknown:
        raise UsageError(f"--config {path}: unknown fields {', '.join(unknown)} for this script.")
    return checked_values({k: v for k, v in values.items() if k not in NOT_SAVED}, config_cls, f"--config {path}")


def saved_config(run_dir: str) -> dict[str, Any]:
    """The config a run folder holds: its ``results.json`` (rewritten with every checkpoint), else
    the ``config.yaml`` written at its start (a run killed between its first checkpoint and its
    first ``results.json`` still resumes)."""
    path = Path(run_dir) / "results.json"
    try:
        return json.loads(path.read_text())["config"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        first_error = err
    try:
        import yaml

        saved = yaml.safe_load((Path(run_dir) / "config.yaml").read_text())
        if isinstance(saved, dict):
            return saved
    except Exception:  # noqa: BLE001 - missing or damaged config.yaml: report the results.json error below
        pass
    raise UsageError(f"--resume {run_dir}: cannot read the run's config from {path} ({first_error}) nor from "
                     "its config.yaml; is this a run folder?") from None
