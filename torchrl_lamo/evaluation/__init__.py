"""Batched, seeded evaluation of any return-conditioned TensorDict policy on TorchRL envs."""

from .evaluator import EVAL_ACTIONS, Evaluator, SeededReset, capped_note, episode_seeds, make_eval_env, parse_targets
from .heldout import HELDOUT_KEYS, heldout_action_loss

__all__ = ["EVAL_ACTIONS", "Evaluator", "SeededReset", "capped_note", "episode_seeds", "make_eval_env", "parse_targets",
           "HELDOUT_KEYS", "heldout_action_loss"]
