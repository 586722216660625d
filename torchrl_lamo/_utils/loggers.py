"""Scalars of a run through ``torchrl.record.loggers`` (csv, tensorboard, wandb, mlflow), under ``<out>/logs``.

W&B and MLflow run offline (W&B's offline mode, MLflow's file store in ``<out>/logs/mlruns``),
so nothing needs a server. ``results.json`` stays the run's summary; the logger is for curves.
A ``--resume`` trains again the steps between the last checkpoint and the interrupt; for the CSV
logger, :func:`trim_csv_scalars` first cuts the rows those steps wrote (so the files of a resumed
run equal an unbroken run's). Other loggers keep the repeated points (their viewers show the last).
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["make_logger", "trim_csv_scalars"]


def make_logger(kind: str, out: Path, name: str):
    """A torchrl ``Logger`` writing under ``out/logs``; ``None`` for ``kind="none"``."""
    if kind in (None, "", "none"):
        return None
    from torchrl.record.loggers import get_logger

    log_dir = Path(out) / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    kwargs = {}
    if kind == "wandb":
        kwargs = {"offline": True, "save_dir": str(log_dir)}
    elif kind == "mlflow":
        kwargs = {"tracking_uri": (log_dir / "mlruns").resolve().as_uri()}
    return get_logger(kind, logger_name=str(log_dir), experiment_name=name, **kwargs)


def trim_csv_scalars(logger, step: int, evaluated_at_step: bool) -> int:
    """Cut what a CSV ``logger``'s files hold beyond a checkpoint taken after ``step`` steps:
    rows of later steps, ``eval/`` rows of ``step`` itself unless its evaluation was saved
    (``evaluated_at_step``), and a last line cut by a kill. Call it before the resumed run logs
    (torchrl's CSV logger opens its files on first write, in append mode). Each changed file is
    rewritten atomically (temporary file, then rename). Returns the number of rows cut; 0 for a
    logger that is not torchrl's ``CSVLogger``."""
    from torchrl.record.loggers.csv import CSVLogger

    if not isinstance(logger, CSVLogger):
        return 0
    scalars = Path(logger.experiment.log_dir) / "scalars"
    cut = 0
    for path in sorted(scalars.rglob("*.csv")):
        is_eval = path.relative_to(scalars).parts[0] == "eval"
        text = path.read_text()
        *whole, partial = text.split("\n")  # partial: "" after a last newline, else a line cut by a kill
        kept = []
        for line in whole:
            head, _, value = line.partition(",")
            try:
                row_step, _ = int(head), float(value)
            except ValueError:
                continue  # not a row as this logger writes them
            if row_step < step or (row_step == step and (evaluated_at_step or not is_eval)):
                kept.append(line)
        body = "".join(f"{line}\n" for line in kept)
        if body != text:
            cut += len(whole) - len(kept) + bool(partial)
            tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
            tmp.write_text(body)
            os.replace(tmp, path)
    return cut
