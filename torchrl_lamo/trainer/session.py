"""What every offline script sets up the same way, in one place: the checked config, device,
precision and threads, the locked run folder with its saved config, the seeded data, the
evaluator, the logger, and the results' header. Each script then keeps only its model, its
loss and its loop body."""

from __future__ import annotations

import time
from typing import Any

import torch

from .._utils.errors import UsageError
from .._utils.runtime import hardware, resolve_device, versions
from .._utils.seeds import eval_episode_seed
from ..envs.tasks import get_task
from ..evaluation import Evaluator, parse_targets
from .config import BaseConfig, config_to_yaml
from .data import load_offline_data
from .._utils.loggers import make_logger
from .loop import OfflineTrainer
from .run_dir import RunDir

__all__ = ["OfflineSession"]


class OfflineSession:
    """Set up one run of an offline trainer (``algorithm`` names it in paths and results).

    Attributes: ``cfg``, ``device``, ``autocast_dtype``, ``task``, ``targets``, ``run``
    (the locked :class:`RunDir`), ``data`` (the :class:`LaMoReplayBuffer`), ``logger``.
    """

    def __init__(self, cfg: BaseConfig, algorithm: str, display_name: str, out_prefix: str | None = None):
        self.t_start = time.perf_counter()
        self.cfg, self.algorithm, self.display_name = cfg, algorithm, display_name
        cfg.dataset = cfg.dataset or f"{cfg.env}-medium"
        cfg.out = cfg.resume or cfg.out or f"runs/{out_prefix or algorithm}-{cfg.env}-r{cfg.ratio:g}-s{cfg.seed}"
        try:
            self.device = resolve_device(cfg.device)
        except (ValueError, RuntimeError) as err:
            raise UsageError(str(err).splitlines()[0]) from None
        self.autocast_dtype = _resolve_precision(cfg.precision, self.device)
        if cfg.compile:  # before the run folder exists: an unsupported setup is a one-line usage error
            _check_compile(cfg, self.device)
        self._threads_before = torch.get_num_threads()  # restored by report(): main() may run in-process
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.task = get_task(cfg.env)
        self.targets = parse_targets(cfg.targets, self.task)
        self.run = RunDir(cfg.out, overwrite=cfg.overwrite, resume=bool(cfg.resume))
        if not cfg.resume:
            self.run.write_config(config_to_yaml(cfg))
        self.data, self.dataset_info = load_offline_data(
            cfg.dataset, self.task, ratio=cfg.ratio, seed=cfg.seed, context_len=cfg.context_len,
            batch_size=cfg.batch_size, generate_transitions=cfg.generate_transitions, data_seed=cfg.data_seed,
            progress=cfg.progress)
        # Seeded after the data: generating a missing dataset draws from the global RNG (the
        # behaviour policy's init), and a run must not depend on whether its data existed.
        torch.manual_seed(cfg.seed)
        print(self.data)
        self.name = f"{out_prefix or algorithm}-{cfg.env}"
        self.logger = make_logger(cfg.logger, self.run.path, self.name)

    def evaluator(self, context_len: int | None = None) -> Evaluator:
        cfg = self.cfg
        return Evaluator(self.task, targets=self.targets, episodes=cfg.eval_episodes,
                         context_len=cfg.context_len if context_len is None else context_len,
                         obs_loc=self.data.obs_loc, obs_scale=self.data.obs_scale,
                         return_scale=self.data.return_scale, max_episode_steps=cfg.eval_max_steps, seed=cfg.seed,
                         device=self.device, autocast_dtype=self.autocast_dtype, workers=cfg.eval_workers,
                         compile=cfg.compile, compile_mode=cfg.compile_mode, compile_backend=cfg.compile_backend)

    def trainer(self, policy: torch.nn.Module, optimizer, scheduler, *, params: dict[str, int],
                evaluator: Evaluator | None = None, stateful: dict[str, Any] | None = None,
                extra_header: dict | None = None, **kwargs) -> OfflineTrainer:
        """The :class:`OfflineTrainer` of this run (its evaluator runs ``policy``).

        With ``--compile`` the trainer compiles ``policy`` in place (see
        :mod:`torchrl_lamo._utils.compile`), so the loss and the evaluator run the compiled
        forward with no change to the script."""
        cfg = self.cfg
        evaluator = evaluator or self.evaluator()
        self._evaluator = evaluator
        return OfflineTrainer(
            run=self.run, model=policy, optimizer=optimizer, scheduler=scheduler,
            evaluate=lambda round_index: evaluator.evaluate(policy, round_index=round_index),
            header=lambda: self.header(params, extra_header or {}), steps=cfg.steps, eval_every=cfg.eval_every,
            batch_size=cfg.batch_size, grad_clip=cfg.grad_clip, checkpoint_every=cfg.checkpoint_every,
            log_every=cfg.log_every, stop_after=cfg.stop_after, logger=self.logger,
            autocast_dtype=self.autocast_dtype, device=self.device,
            stateful={"sampler": self.data, **(stateful or {})}, resume=bool(cfg.resume), progress=cfg.progress,
            name=self.name, **{"compile": cfg.compile, "compile_mode": cfg.compile_mode,
                               "compile_backend": cfg.compile_backend, **kwargs})

    def header(self, params: dict[str, int], extra: dict) -> dict:
        cfg = self.cfg
        return {
            "algorithm": self.algorithm,
            "config": {**cfg.to_dict(), "name": f"{self.display_name} {cfg.env} ratio {cfg.ratio:g} seed {cfg.seed}",
                       "resolved_device": str(self.device), "targets_parsed": self.targets, "task": self.task.name,
                       "env_id": self.task.env_id, "return_scale": self.data.return_scale,
                       "autocast_dtype": None if self.autocast_dtype is None else str(self.autocast_dtype),
                       "seeds": {"train": cfg.seed, "data_generation": cfg.data_seed,
                                 "eval_episode_seed_rule": "1e6*(seed+1) + round*episodes + j",
                                 "first_eval_episode_seed": eval_episode_seed(cfg.seed, 0, cfg.eval_episodes)},
                       "versions": versions(), "hardware": hardware()},
            "dataset": {**self.data.info(), **self.dataset_info},
            "params": params,
            **extra,
            "script_wall_time_s": time.perf_counter() - self.t_start,
        }

    def report(self, results: dict) -> dict:
        """Close the evaluator and the run folder; print the score line of a finished run."""
        ev = getattr(self, "_evaluator", None)
        if ev is not None:
            ev.close()
        self.run.close()
        torch.set_num_threads(self._threads_before)
        if results["finished"]:
            d = results["score_detail"]
            print(f"score {results['score']:.1f} (best target {d['best_target']:g}; per target "
                  + ", ".join(f"{k}: {v:.1f}" for k, v in d["per_target"].items())
                  + f") | wall {time.perf_counter() - self.t_start:.0f} s | {self.run.path}")
        return results


def _resolve_precision(name: str, device: torch.device):
    from .._utils.precision import resolve_precision

    try:
        return resolve_precision(name, device)
    except ValueError as err:
        raise UsageError(str(err)) from None


def _check_compile(cfg: BaseConfig, device: torch.device) -> None:
    from .._utils.compile import check_compile_support

    try:
        check_compile_support(device, cfg.compile_mode, cfg.compile_backend)
    except ValueError as err:
        raise UsageError(str(err)) from None
