"""Making offline data: behaviour policies, controllers, generation and its command line.

This part sits above :mod:`torchrl_lamo.datasets` (which only reads data) and below the
trainer: a run that may generate missing data asks :func:`ensure_dataset` here.

* :func:`generate_dataset`: a D4RL-style Minari dataset from a task's behaviour (the
  committed SAC policy for MuJoCo and Reacher2d, a RAM controller for Atari, the scripted
  controller for Kitchen); :func:`collect_episodes`, :func:`using_minari_root`;
* :func:`ensure_dataset`: resolve a run's dataset, generating it when the run asks for that;
* the behaviour policies (:mod:`.behaviour`): :func:`load_policy`, :func:`load_policy_card`,
  :func:`policy_path`, :func:`evaluate_policy`, :class:`BatchedPolicy`; their SAC training
  (:mod:`.sac`): :func:`train_policy` (both imported on first use: torchrl's objectives and
  collectors are heavy);
* the controllers: :mod:`.atari_controllers` (Atari RAM controllers and their cards),
  :mod:`.kitchen_controller` (the scripted Franka Kitchen controller).

Command line: ``python -m torchrl_lamo.datasets {generate,train-policy,info,...}`` (:mod:`.cli`).
"""
from .._utils.lazy import lazy_exports

_LAZY = {  # each loads its module on first use: the generator imports torch and gymnasium, the
    # behaviour-policy modules torchrl's objectives and collectors
    "ensure_dataset": "ensure",
    "MAX_NUM_ENVS": "generate",
    "check_data_root": "generate",
    "collect_episodes": "generate",
    "generate_dataset": "generate",
    "using_minari_root": "minari_writing",
    "BatchedPolicy": "behaviour",
    "evaluate_policy": "behaviour",
    "export_closest_snapshot": "sac",
    "load_policy": "behaviour",
    "load_policy_card": "behaviour",
    "make_actor_net": "behaviour",
    "policy_path": "behaviour",
    "train_policy": "sac",
}

__getattr__, __dir__ = lazy_exports(__name__, globals(), _LAZY)

__all__ = [
    "MAX_NUM_ENVS",
    "BatchedPolicy",
    "check_data_root",
    "collect_episodes",
    "ensure_dataset",
    "evaluate_policy",
    "export_closest_snapshot",
    "generate_dataset",
    "load_policy",
    "load_policy_card",
    "make_actor_net",
    "policy_path",
    "train_policy",
    "using_minari_root",
]
