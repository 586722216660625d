"""An offline LaMo run folder as the start of online fine-tuning (``online_lamo.py --init-from DIR``):

* :func:`check_offline_run`: the folder is a finished or checkpointed run of ``offline_lamo.py``
  on the same data (its actor's inputs were normalised with that data's statistics: another
  dataset, ratio or seed would feed it wrong observations), and the config adopts its dataset;
* :func:`run_pretrained`: whether that run's LM had its pre-trained weights (the record's name);
* :func:`stochastic_actor_from_run`: the run's actor with a fresh log-std head, and what it came from.

Nothing here imports torch at module level: :func:`check_offline_run` runs in the config's
validation, before any work (``--help`` and refused flags answer in about a second).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from .config import UsageError

__all__ = ["check_offline_run", "run_pretrained", "stochastic_actor_from_run"]


def _results(init_from: str) -> dict:
    results = Path(init_from) / "results.json"
    try:
        return json.loads(results.read_text())
    except (OSError, ValueError) as err:
        raise UsageError(f"--init-from {init_from}: {results} cannot be read ({err}).") from None


def check_offline_run(cfg) -> None:
    """Refuses (:class:`UsageError`, one line) an ``cfg.init_from`` that is not a run of
    ``offline_lamo.py`` with this config's env, ratio, context length, dataset and seed; then
    sets ``cfg.dataset`` (and ``cfg.generate_transitions`` when unset) to the run's."""
    path = Path(cfg.init_from)
    if not path.is_dir() or not (path / "results.json").exists() or not (path / "checkpoint.safetensors").exists():
        raise UsageError(f"--init-from {cfg.init_from}: not a finished or checkpointed run folder (needs "
                         "results.json and checkpoint.safetensors); pass an --out folder of offline_lamo.py.")
    res = _results(cfg.init_from)
    if res.get("algorithm") != "lamo":
        raise UsageError(f"--init-from {cfg.init_from}: a run of {res.get('algorithm')!r}, not of offline_lamo.py.")
    run = res.get("config") or {}
    for name in ("env", "ratio", "context_len"):
        mine, flag = getattr(cfg, name), f"--{name.replace('_', '-')}"
        if run.get(name) != mine:
            raise UsageError(f"--init-from {cfg.init_from}: that run has {name} {run.get(name)!r}, this one "
                             f"{flag} {mine!r}; fine-tune on the data it was trained on (pass {flag} {run.get(name)}).")
    if (cfg.dataset or None) not in (None, run.get("dataset")):
        raise UsageError(f"--init-from {cfg.init_from}: that run trained on --dataset {run.get('dataset')}, "
                         f"not {cfg.dataset}.")
    if run.get("seed") != cfg.seed:
        raise UsageError(f"--init-from {cfg.init_from}: that run has seed {run.get('seed')} (its subsample of "
                         f"the data), this one --seed {cfg.seed}; pass --seed {run.get('seed')}.")
    cfg.dataset = run.get("dataset") or cfg.dataset
    if run.get("generate_transitions") and not cfg.generate_transitions:
        cfg.generate_transitions = run.get("generate_transitions")


def run_pretrained(init_from: str) -> bool:
    """Whether the run folder's LM was loaded with its pre-trained weights (its config's ``pretrained``)."""
    try:
        return json.loads((Path(init_from) / "results.json").read_text())["config"]["pretrained"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise UsageError(f"--init-from {init_from}: its results.json does not say whether the LM was "
                         f"pre-trained ({err!r}).") from None


def stochastic_actor_from_run(init_from: str, obs_dim: int, act_dim: int):
    """``(actor, info)``: a stochastic :class:`~torchrl_lamo.modules.LaMoActor` of the run's own
    config with its trained weights and a fresh log-std head (the only new parameters), and
    ``info`` for results.json (the run, its steps and score, the actor config, the new names)."""
    from torchrl_lamo.modules.actor import LaMoActor, read_run

    try:
        run_config, weights = read_run(init_from)
        lcfg = dataclasses.replace(run_config, stochastic=True)
    except (OSError, ValueError) as err:
        raise UsageError(f"--init-from {init_from}: {err}") from None
    if (lcfg.obs_dim, lcfg.act_dim) != (obs_dim, act_dim):
        raise UsageError(f"--init-from {init_from}: its actor has obs/act dims {lcfg.obs_dim}/{lcfg.act_dim}, "
                         f"the data {obs_dim}/{act_dim}.")
    actor = LaMoActor(lcfg)
    missing, unexpected = actor.load_state_dict(weights, strict=False)
    trainable = {n for n, p in actor.named_parameters() if p.requires_grad}
    new = sorted(n for n in trainable - set(weights))
    if unexpected or any(not n.startswith("action_log_std.") for n in new):
        raise UsageError(f"--init-from {init_from}: its checkpoint does not fit a LaMo actor of its own "
                         f"config (unexpected {sorted(unexpected)[:3]}, missing {new[:3]}).")
    try:
        run_res = json.loads((Path(init_from) / "results.json").read_text())
    except (OSError, ValueError):
        run_res = {}
    info = {"run": str(Path(init_from).resolve()), "run_steps": (run_res.get("train") or {}).get("steps"),
            "run_score": run_res.get("score"), "actor_config": lcfg.to_dict(), "new_parameters": new}
    return actor, info
