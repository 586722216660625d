"""Batched, seeded evaluation of any return-conditioned TensorDict policy on TorchRL envs."""

from .evaluator import EVAL_ACTIONS, Evaluator, SeededReset, capped_note, episode_seeds, make_eval_env, parse_targets

__all__ = ["EVAL_ACTIONS", "Evaluator", "SeededReset", "capped_note", "episode_seeds", "make_eval_env", "parse_targets"]
