"""A run that stops learning: non-finite losses, gradients, weights or evaluation returns end
it (:class:`TrainingDiverged`, exit 3); a finite loss explosion is warned about once and kept
in ``results.json``.

Each step's loss sum and gradient norm stay on the device and are read (one read for many
steps) at the next logged step or save, so watching costs no synchronisation per step. Every
rank checks at the same steps; ranks agree on the earliest bad step.
"""

from __future__ import annotations

import math

import torch

from .._utils.distributed import DistInfo
from .._utils.errors import TrainingDiverged
from .scoring import EXPLOSION_REFERENCE_ROWS, loss_explosion

__all__ = ["DivergenceWatch", "diverged_error", "first_non_finite", "run_warnings"]


class DivergenceWatch:
    """What diverged, if anything: ``found`` is ``{"step", "what", "value"}`` or ``None``."""

    def __init__(self, dist: DistInfo, total_steps: int):
        self.dist, self.total_steps = dist, int(total_steps)
        self.found: dict | None = None
        self._unchecked: list = []  # (step, loss sum, grad norm, loss terms) not yet read
        self._explosion_warned = False

    def record(self, step: int, total: torch.Tensor, grad_norm: torch.Tensor, terms: dict) -> None:
        """Keep a step's loss sum, gradient norm and loss terms (detached, not read)."""
        self._unchecked.append((step, total.detach(), grad_norm.detach(), {k: v.detach() for k, v in terms.items()}))

    def check(self) -> bool:
        """Read the steps recorded since the last check and record the first non-finite one;
        ``True`` once the run diverged (a collective under torchrun)."""
        if self.found is not None:
            return True
        pending, self._unchecked = self._unchecked, []
        local = None
        if pending:
            dev = pending[0][1].device
            vals = torch.stack([torch.stack([t.float().reshape(()).to(dev), g.float().reshape(()).to(dev)])
                                for _, t, g, _ in pending])
            finite = torch.isfinite(vals).all(dim=1).tolist()
            local = next((i for i, ok in enumerate(finite) if not ok), None)
        # The earliest bad step has the largest code, so the ranks' maximum names it.
        code = self.total_steps + 1 - pending[local][0] if local is not None else 0
        agreed = self.dist.max_int(code)
        if not agreed:
            return False
        step = self.total_steps + 1 - agreed
        if local is not None and pending[local][0] == step:
            _, total, gnorm, terms = pending[local]
            values = {k: float(v) for k, v in terms.items()}
            bad = [k for k, v in values.items() if not math.isfinite(v)]
            if bad:
                what, value = f"non-finite loss {', '.join(bad)}", values[bad[0]]
            elif not math.isfinite(float(total)):
                what, value = "non-finite loss (the sum of the loss_* terms)", float(total)
            else:
                what, value = "non-finite gradient norm", float(gnorm)
            self.found = {"step": step, "what": what, "value": str(value)}
        else:
            self.found = {"step": step, "what": "non-finite loss or gradient on another process", "value": "nan"}
        return True

    def check_weights(self, step: int, saved: dict) -> bool:
        """A finite loss and gradient can still leave non-finite weights (an infinite weight decay
        or step size): checked once per save, on every rank (replicas agree; FSDP's are whole)."""
        bad = first_non_finite(saved)
        if self.dist.max_int(1 if bad else 0):
            where, value = bad or ("another process's copy", "nan")
            self.found = {"step": step, "what": f"non-finite weights after the optimiser step ({where})",
                          "value": value}
            return True
        return False

    def check_evaluation(self, step: int, rows: list[dict]) -> bool:
        """Finite weights (checked by the save before the round) whose policy's return is not."""
        bad = next((r for r in rows if not all(math.isfinite(r[k]) for k in ("mean_return", "normalized_score"))),
                   None)
        if bad is None:
            return False
        self.found = {"step": step, "what": f"non-finite evaluation return (target {bad['target_return']:g})",
                      "value": str(bad["mean_return"])}
        return True

    def resumed(self, train_log: list[dict]) -> None:
        """A resumed run warned already if its saved log holds the explosion."""
        self._explosion_warned = loss_explosion(train_log) is not None

    def explosion_warning(self, train_log: list[dict], row: dict) -> str | None:
        """The warning, the first time a logged loss explodes while finite (the rule:
        :func:`~torchrl_lamo.trainer.scoring.loss_explosion`), else ``None``."""
        if self._explosion_warned:
            return None
        hit = loss_explosion([*train_log[:min(len(train_log) - 1, EXPLOSION_REFERENCE_ROWS)], row])
        if hit is None:
            return None
        self._explosion_warned = True
        return (f"the loss exploded at step {hit['step']}: {hit['loss']:.3g}, {hit['ratio']:.3g} x the median "
                f"of the first logged steps ({hit['reference']:.3g}); the run goes on, but check --lr "
                "(results.json: \"loss_explosion\").")


def diverged_error(found: dict, *, name: str, run_path, checkpoint_step: int | None, clipped: bool,
                   is_main: bool) -> TrainingDiverged:
    """The error a diverged run stops with (its text on rank 0 only)."""
    kept = (f"the last finite checkpoint (step {checkpoint_step}) is kept in {run_path}, nothing "
            "was saved after it" if checkpoint_step is not None
            else f"no checkpoint had been saved in {run_path} before it")
    advice = "lower --lr" if clipped else "lower --lr or clip the gradients (--grad-clip)"
    return TrainingDiverged(
        f"[{name}] training diverged at step {found['step']} ({found['what']}: {found['value']}); {kept} "
        f"(results.json: \"status\": \"diverged\"); {advice}, then start again with --overwrite."
        if is_main else "")


def run_warnings(train_log: list[dict], extra_evals: list[dict], evals: list[dict] = ()) -> list[str]:
    """``results["warnings"]``: the loss explosion, a non-finite held-out action loss in the
    evaluation rows ``evals``, and the non-finite extra evaluations."""
    out = []
    hit = loss_explosion(train_log)
    if hit is not None:
        out.append(f"loss exploded at step {hit['step']} ({hit['ratio']:.3g} x the first logged steps' median)")
    bad = sorted({e["step"] for e in evals if isinstance(e.get("heldout_action_loss"), float)
                  and not math.isfinite(e["heldout_action_loss"])})
    out += [f"heldout_action_loss at step {s} is not finite (written as null)" for s in bad]
    for row in extra_evals:
        out += [f"{k} at step {row['step']} is not finite (written as null)" for k, v in row.items()
                if k != "step" and isinstance(v, float) and not math.isfinite(v)]
    return out


def first_non_finite(obj, where: str = "") -> tuple[str, str] | None:
    """``(name, value)`` of the first floating tensor in ``obj`` (nested dicts / lists) holding a
    NaN or an infinity, or ``None``: one read for all of them (the bad one is then looked up)."""
    found: list[tuple[str, torch.Tensor]] = []

    def walk(o, name):
        if isinstance(o, torch.Tensor):
            if o.is_floating_point() and o.numel():
                found.append((name, o))
        elif isinstance(o, dict):
            for k, v in o.items():
                walk(v, f"{name}.{k}" if name else str(k))
        elif isinstance(o, (list, tuple)):
            for i, v in enumerate(o):
                walk(v, f"{name}[{i}]")

    walk(obj, where)
    if not found:
        return None
    dev = found[0][1].device
    ok = torch.stack([torch.isfinite(t).all().to(dev) for _, t in found]).tolist()
    for (name, t), good in zip(found, ok):
        if not good:
            return name, str(t[~torch.isfinite(t)].flatten()[0].item())
    return None
