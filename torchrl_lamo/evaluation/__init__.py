"""Batched, seeded evaluation of any return-conditioned TensorDict policy on TorchRL envs."""

from .evaluator import Evaluator, SeededReset, episode_seeds, make_eval_env, parse_targets

__all__ = ["Evaluator", "SeededReset", "episode_seeds", "make_eval_env", "parse_targets"]
