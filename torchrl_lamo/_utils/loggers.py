"""Scalars of a run through ``torchrl.record.loggers`` (csv, tensorboard, wandb, mlflow), under ``<out>/logs``.

W&B and MLflow run offline (W&B's offline mode, MLflow's file store in ``<out>/logs/mlruns``),
so nothing needs a server. ``results.json`` stays the run's summary; the logger is for curves.
After a ``--resume`` the CSV files may repeat the steps between the last checkpoint and the
interrupt (they are appended to, and those steps are trained again, identically).
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["make_logger"]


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
