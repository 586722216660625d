"""The paper's score of a run and the run's figure (``curve.png``)."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from .._utils.io import atomic_path

__all__ = ["paper_score", "plot_curve", "loss_explosion", "EXPLOSION_FACTOR", "EXPLOSION_REFERENCE_ROWS"]

EXPLOSION_FACTOR = 1e3
EXPLOSION_REFERENCE_ROWS = 5


def _loss_magnitude(row: dict) -> float:
    """The sum of ``|loss_*|`` of one ``train_log`` row (its finite terms)."""
    return sum(abs(v) for k, v in row.items()
               if k.startswith("loss_") and isinstance(v, (int, float)) and np.isfinite(v))


def loss_explosion(train_log: list[dict], factor: float = EXPLOSION_FACTOR,
                   reference_rows: int = EXPLOSION_REFERENCE_ROWS) -> dict[str, Any] | None:
    """The first logged row whose loss exploded while finite, or ``None``.

    The rule: row ``i``'s loss (the sum of ``|loss_*|``) exceeds ``factor`` (1e3) times the
    median loss of the rows before it among the first ``reference_rows`` (5) logged rows. A loss
    only ever falls that far in a healthy run; ``--lr 10`` on the smoke preset takes it from 0.06
    to 3e6 in one step. Returns ``{step, loss, reference, ratio, rule}``."""
    mags = [_loss_magnitude(r) for r in train_log]
    refs = [float(np.median(mags[:i])) for i in range(1, min(len(mags), reference_rows + 1))]
    for i in range(1, len(train_log)):
        ref, loss = refs[min(i, reference_rows) - 1], mags[i]
        if ref > 0 and loss > factor * ref:
            return {"step": train_log[i]["step"], "loss": loss, "reference": ref, "ratio": loss / ref,
                    "rule": f"sum of |loss_*| > {factor:g} x the median of the first {reference_rows} logged rows"}
    return None


def paper_score(evals: list[dict], total_steps: int, window: float = 0.2) -> dict[str, Any]:
    """The paper's score: per target, the mean normalised score over the evaluations in the
    last ``window`` fraction of training (``step > (1 - window) * total_steps``; the last
    evaluation alone if none falls there); ``score`` is the best target's value.

    ``capped_note`` is ``""``, or says how many of the episodes behind ``score`` the evaluator's
    step cap cut (:func:`torchrl_lamo.evaluation.capped_note`): such a score is not one of full games."""
    from ..evaluation.evaluator import capped_note

    if not evals:
        return {"score": None, "best_target": None, "per_target": {}, "window_start_step": None, "capped_note": ""}
    start = (1.0 - window) * total_steps
    per_target: dict[str, float] = {}
    used: dict[str, list[dict]] = {}
    for tgt in sorted({e["target_return"] for e in evals}):
        rows = [e for e in evals if e["target_return"] == tgt]
        inside = [e for e in rows if e["step"] > start] or [max(rows, key=lambda e: e["step"])]
        per_target[f"{float(tgt):g}"] = float(np.mean([e["normalized_score"] for e in inside]))
        used[f"{float(tgt):g}"] = inside
    best = max(per_target, key=per_target.get)
    return {"score": per_target[best], "best_target": float(best), "per_target": per_target,
            "window_start_step": start, "capped_note": capped_note(used[best])}


def plot_curve(results: dict, path: str | os.PathLike) -> None:
    """Normalised score vs step per target (left) and the training losses with the held-out
    action loss of each evaluation (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    extra = results.get("extra_evals") or []
    fig, axes = plt.subplots(1, 3 if extra else 2, figsize=(16 if extra else 11, 4))
    ax1, ax2 = axes[0], axes[1]
    evals = results.get("evals", [])
    for tgt in sorted({e["target_return"] for e in evals}):
        rows = sorted((e for e in evals if e["target_return"] == tgt), key=lambda e: e["step"])
        steps = [e["step"] for e in rows]
        mean = np.array([e["normalized_score"] for e in rows])
        std = np.array([e.get("normalized_std", 0.0) for e in rows])
        ax1.plot(steps, mean, marker="o", label=f"target {tgt:g}")
        ax1.fill_between(steps, mean - std, mean + std, alpha=0.15)
    ax1.set_xlabel("training step")
    ax1.set_ylabel("D4RL normalised score (%)")
    title = results.get("config", {}).get("name", "run")
    score = results.get("score")
    ax1.set_title(f"{title}: score {score:.1f}" if isinstance(score, (int, float)) else title)
    if evals:
        ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    log = results.get("train_log", [])
    held = []
    if log:
        steps = [r["step"] for r in log]
        # every loss the run logs: the offline trainer's loss_action / loss_language, the online
        # trainer's loss_log_likelihood / loss_entropy / loss_alpha
        plotted = []
        for key in sorted({k for r in log for k in r if k.startswith("loss_")}):
            rows = [r for r in log if isinstance(r.get(key), (int, float)) and np.isfinite(r[key])]
            if any(r[key] for r in rows):  # a term that is off (lambda 0) logs zeros: not drawn
                ax2.plot([r["step"] for r in rows], [r[key] for r in rows], label=key)
                plotted += [r[key] for r in rows]
        held = sorted({(e["step"], e["heldout_action_loss"]) for e in evals
                       if isinstance(e.get("heldout_action_loss"), (int, float))})
        if held:  # the same action loss on trajectories never trained on (one value per evaluation)
            ax2.plot([h[0] for h in held], [h[1] for h in held], marker="o", label="heldout_action_loss")
            plotted += [h[1] for h in held]
        # the online losses go negative (a log-likelihood of a density, an entropy bonus): symlog
        ax2.set_yscale("log" if all(v > 0 for v in plotted) else "symlog")
        if ax2.get_legend_handles_labels()[0]:
            ax2.legend(fontsize=8)
    ax2.set_xlabel("training step")
    ax2.set_ylabel("loss")
    ax2.set_title("training losses, held-out action loss" if log and held else "training losses")
    ax2.grid(alpha=0.3)
    if extra:  # e.g. the held-out language CE: does the LM keep its language ability?
        ax3 = axes[2]
        for key in sorted({k for row in extra for k in row if k != "step"}):
            rows = [r for r in extra if key in r]
            ax3.plot([r["step"] for r in rows], [r[key] for r in rows], marker="o", label=key)
        ax3.set_xlabel("training step")
        ax3.set_title("language ability (held-out corpus)")
        ax3.legend(fontsize=8)
        ax3.grid(alpha=0.3)
    fig.tight_layout()
    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)
