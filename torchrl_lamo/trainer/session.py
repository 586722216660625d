"""What every offline script sets up the same way, in one place: the checked config, device,
precision and threads, the locked run folder with its saved config, the seeded data, the
evaluator, the logger, and the results' header. Each script then keeps only its model, its
loss and its loop body."""

from __future__ import annotations

import functools
import sys
import time
from pathlib import Path
from typing import Any

import torch

from .._utils.distributed import init_distributed, kept_data_fingerprint, per_rank, rank_seed
from .._utils.errors import UsageError
from .._utils.runtime import hardware, resolve_device, source_revision, versions
from .._utils.seeds import eval_episode_seed
from ..envs.tasks import default_dataset, get_task
from ..evaluation import Evaluator, parse_targets
from .config import BaseConfig, config_to_yaml
from .data import load_offline_data, small_data_warning
from .._utils.loggers import make_logger
from .checkpointing import CheckpointContents
from .loop import OfflineTrainer
from .optim import optimizer_record
from .schedule import TrainSchedule
from .step import StepOptions
from .run_dir import RunDir

__all__ = ["OfflineSession"]


class OfflineSession:
    """Set up one run of an offline trainer (``algorithm`` names it in paths and results).

        s = OfflineSession(cfg, "bc", "BC").start()   # constructing it changes nothing global
        ...
        return s.report(trainer.finish())            # undoes what start() set

    Attributes, once started: ``cfg``, ``device``, ``autocast_dtype``, ``task``, ``targets``,
    ``run`` (the locked :class:`RunDir`), ``data`` (the :class:`LaMoReplayBuffer`), ``logger``.
    """

    def __init__(self, cfg: BaseConfig, algorithm: str, display_name: str, out_prefix: str | None = None,
                 data_parallel: bool = False):
        self.cfg, self.algorithm, self.display_name = cfg, algorithm, display_name
        self._out_prefix, self._data_parallel, self._distributed = out_prefix, bool(data_parallel), False
        self._started = False

    def start(self) -> OfflineSession:
        """Set the run up: fill in ``cfg.dataset`` and ``cfg.out``, the device, the process group
        under torchrun, torch's threads (``--threads``), the locked run folder, the data, then the
        seed of the global RNG. Everything global a run changes happens here, not in the
        constructor; :meth:`report` undoes it (threads, run folder, process group)."""
        if self._started:
            raise RuntimeError("OfflineSession.start() runs once per session.")
        self._started = True
        self.t_start = time.perf_counter()
        self._configure()
        self._threads_before = torch.get_num_threads()  # restored by report(): main() may run in-process
        if self.cfg.threads:
            torch.set_num_threads(self.cfg.threads)
        self.task = get_task(self.cfg.env)
        self.targets = parse_targets(self.cfg.targets, self.task)
        # Only rank 0 owns (locks, writes) the run folder; the others learn its path, or its error.
        self.run = self.dist.main_first(lambda: self._open_run_dir() if self.dist.is_main else None)
        self.run_path = Path(self.cfg.out)
        self._load_data()
        # Seeded after the data: generating a missing dataset draws from the global RNG (the
        # behaviour policy's init), and a run must not depend on whether its data existed.
        torch.manual_seed(self.seed)
        self._report_data()
        self.name = f"{self._out_prefix or self.algorithm}-{self.cfg.env}"
        self.logger = make_logger(self.cfg.logger, self.run.path, self.name) if self.dist.is_main else None
        return self

    def _configure(self) -> None:
        """The config's derived values, the device and process group, and the checks that make a
        wrong setup a one-line usage error before the run folder exists."""
        cfg, display_name = self.cfg, self.display_name
        cfg.dataset = cfg.dataset or default_dataset(cfg.env)
        cfg.out = cfg.resume or cfg.out or f"runs/{self._out_prefix or self.algorithm}-{cfg.env}-r{cfg.ratio:g}-s{cfg.seed}"
        try:
            self.device = resolve_device(cfg.device)
        except (ValueError, RuntimeError) as err:
            raise UsageError(str(err).splitlines()[0]) from None
        # Under torchrun: join the process group; each rank on its own GPU (LOCAL_RANK).
        self.dist = init_distributed(self.device.type)
        if self.dist.enabled and not self._data_parallel:
            raise UsageError(f"{display_name} does not train data-parallel: run it without torchrun (one process; "
                             "docs/distributed.md lists the scripts that do).")
        if cfg.fsdp and not self.dist.enabled:
            raise UsageError("--fsdp shards the model across torchrun processes; run it under "
                             "`torchrun --nproc_per_node N` (N >= 2), or drop --fsdp.")
        if self.dist.enabled and self.device.type == "cuda":
            self.device = torch.device("cuda", self.dist.local_rank)
        self.batch_size = per_rank(cfg.batch_size, self.dist, "--batch-size")  # this rank's share
        self.seed = rank_seed(cfg.seed, self.dist.rank)  # this rank's streams (cfg.seed on rank 0)
        if not self.dist.is_main:
            cfg.progress = False  # one progress bar, rank 0's
        self.autocast_dtype = _resolve_precision(cfg.precision, self.device)
        if cfg.compile:
            _check_compile(cfg, self.device)

    def _load_data(self) -> None:
        cfg = self.cfg
        # On --resume, the data the run started on (pinned in its folder): another id or other content is refused.
        pinned = self.run.pinned_data() if self.run is not None and cfg.resume else None
        # Rank 0 first, then the first rank of each other node, then the rest: one rank per node
        # generates a missing dataset (or builds its cache) while the node's others wait.
        self.data, self.dataset_info = self.dist.node_first(lambda: load_offline_data(
            cfg.dataset, self.task, ratio=cfg.ratio, seed=cfg.seed, context_len=cfg.context_len,
            batch_size=self.batch_size, generate_transitions=cfg.generate_transitions, data_seed=cfg.data_seed,
            progress=cfg.progress, pinned=pinned, run_path=cfg.out, heldout_episodes=cfg.heldout_episodes,
            heldout_segments=cfg.heldout_segments))
        # Nodes without a shared file system each hold their own copy: train only if all are the same.
        self.dist.check_same_data(self.dataset_info.get("fingerprint") or kept_data_fingerprint(self.data),
                                  f"--dataset {cfg.dataset}")
        if self.run is not None and not (pinned or {}).get("fingerprint"):
            self.run.pin_data({"dataset": cfg.dataset, "resolved_id": self.data.dataset_id,
                               "fingerprint": self.dataset_info["fingerprint"], "ratio": cfg.ratio, "seed": cfg.seed,
                               "pinned_at": "resume" if cfg.resume else "start"})
        if self.dist.rank > 0:
            # Same kept trajectories on every rank (the subsampling uses cfg.seed), own segment stream.
            self.data.generator.manual_seed(self.seed)

    def _report_data(self) -> None:
        self.print(self.data)
        note = small_data_warning(self.data, self.task)
        if note:  # printed, and kept in results.json's dataset entry
            self.print(note, file=sys.stderr)
            self.dataset_info["warning"] = note
        if self.dataset_info.get("note"):  # a dataset accepted on its dimensions alone (no env id): kept too
            self.print(self.dataset_info["note"], file=sys.stderr)

    def _open_run_dir(self) -> RunDir:
        cfg = self.cfg
        run = RunDir(cfg.out, overwrite=cfg.overwrite, resume=bool(cfg.resume), algorithm=self.algorithm,
                     logs=cfg.logger not in (None, "", "none"))
        if not cfg.resume:
            run.write_config(config_to_yaml(cfg))
        return run

    def print(self, *args, **kwargs) -> None:
        """``print`` on rank 0 only (one copy of each line under torchrun)."""
        if self.dist.is_main:
            print(*args, **kwargs)

    def distribute(self, module: torch.nn.Module, actor: torch.nn.Module | None = None) -> torch.nn.Module:
        """``module`` (the loss module, whose forward runs the model) wrapped in
        ``DistributedDataParallel`` under torchrun, else ``module`` itself. Its trainable
        parameters are broadcast from rank 0 once and their gradients averaged at every
        backward; state dicts stay those of the unwrapped model. Call it once per run, before
        the optimiser is built, and run one forward and backward of it per step (evaluations
        bypass it).

        With ``--fsdp``, ``actor`` (a :class:`~torchrl_lamo.LaMoActor`) is sharded in place
        instead (:func:`torchrl_lamo.modules.sharding.fully_shard_actor`) and ``module`` is
        returned as it is: FSDP averages the gradients itself."""
        self._distributed = True
        if self.cfg.fsdp:
            return self._fully_shard(module, actor)
        if not self.dist.enabled:
            return module
        from torch.nn.parallel import DistributedDataParallel

        import inspect

        ids = [self.device.index] if self.device.type == "cuda" else None
        # No buffer of ours changes in training: do not re-send them before every forward.
        no_sync = ({"forward_sync_buffers": False}
                   if "forward_sync_buffers" in inspect.signature(DistributedDataParallel).parameters
                   else {"broadcast_buffers": False})
        # static_graph: the same parameters take part in every step (TorchRL's DT never uses its
        # GPT-2 token embedding: inputs come as embeddings), which DDP then handles without the
        # per-step search of find_unused_parameters.
        return DistributedDataParallel(module, device_ids=ids, static_graph=True, **no_sync)

    def evaluator(self, context_len: int | None = None) -> Evaluator:
        """The run's evaluator (the config's evaluation protocol); :meth:`report` closes it."""
        cfg = self.cfg
        ev = Evaluator(self.task, targets=self.targets, episodes=cfg.eval_episodes,
                       context_len=cfg.context_len if context_len is None else context_len,
                       obs_loc=self.data.obs_loc, obs_scale=self.data.obs_scale,
                       return_scale=self.data.return_scale, max_episode_steps=cfg.eval_max_steps, seed=cfg.seed,
                       eval_action=getattr(cfg, "eval_action", "sample"),  # LaMo's Config has it (Atari protocol)
                       device=self.device, autocast_dtype=self.autocast_dtype, workers=cfg.eval_workers,
                       # FSDP: every forward is a collective, so every rank runs every episode
                       rank=0 if cfg.fsdp else self.dist.rank, world_size=1 if cfg.fsdp else self.dist.world_size,
                       compile=cfg.compile, compile_mode=cfg.compile_mode, compile_backend=cfg.compile_backend)
        self._evaluator = ev  # closed by report()
        return ev

    def trainer(self, policy: torch.nn.Module, optimizer, scheduler, *, params: dict[str, int],
                evaluator: Evaluator | None = None, stateful: dict[str, Any] | None = None,
                extra_header: dict | None = None, heldout_policy: torch.nn.Module | None = None,
                trainable_state=None, load_trainable_state=None, extra_evaluate=None) -> OfflineTrainer:
        """The :class:`OfflineTrainer` of this run (its evaluator runs ``policy``), resumed from
        its checkpoint on ``--resume``. ``stateful``, ``trainable_state``, ``load_trainable_state``:
        see :class:`~torchrl_lamo.trainer.checkpointing.CheckpointContents`; ``extra_evaluate``:
        see :class:`OfflineTrainer`.

        Each evaluation row also carries ``heldout_action_loss`` and ``heldout_positions``
        (:meth:`heldout_loss`) of ``heldout_policy`` (default ``policy``: any module writing
        ``action_pred`` from a ``[B, K]`` batch).

        With ``--compile`` the trainer compiles ``policy`` in place (see
        :mod:`torchrl_lamo._utils.compile`), so the loss and the evaluator run the compiled
        forward with no change to the script."""
        cfg = self.cfg
        if self.dist.enabled and not self._distributed:
            raise RuntimeError("under torchrun, pass the loss module through session.distribute() before "
                               "building the optimiser and the trainer.")
        evaluator = evaluator or self.evaluator()
        self._evaluator = evaluator
        heldout_policy = policy if heldout_policy is None else heldout_policy

        def evaluate(round_index: int) -> list[dict]:
            rows = evaluator.evaluate(policy, round_index=round_index)
            held = self.heldout_loss(heldout_policy)  # one value per round, in each target's row
            return [{**r, **held} for r in rows]

        options = StepOptions.from_config(cfg, autocast_dtype=self.autocast_dtype, device=self.device)
        trainer = OfflineTrainer(
            run=self.run, model=policy, optimizer=optimizer, scheduler=scheduler, evaluate=evaluate,
            header=lambda: self.header(params, {"optimizer": optimizer_record(optimizer), **(extra_header or {})}),
            schedule=TrainSchedule.from_config(cfg),
            options=options, checkpoint=self.checkpoint_contents(stateful, trainable_state, load_trainable_state),
            extra_evaluate=extra_evaluate, logger=self.logger, dist=self.dist, run_path=self.run_path,
            progress=cfg.progress, name=self.name)
        if cfg.resume:
            trainer.resume()
        return trainer

    def checkpoint_contents(self, stateful: dict[str, Any] | None = None, trainable_state=None,
                            load_trainable_state=None) -> CheckpointContents:
        """What this run's checkpoint holds: the segment sampler's stream, then ``stateful``."""
        return CheckpointContents(stateful={"sampler": self.data, **(stateful or {})},
                                  trainable_state=trainable_state, load_trainable_state=load_trainable_state)

    def heldout_loss(self, policy: torch.nn.Module) -> dict:
        """``{"heldout_action_loss", "heldout_positions"}`` of ``policy`` on the data's fixed
        held-out segments (:func:`torchrl_lamo.evaluation.heldout_action_loss`: MSE, or
        cross-entropy for discrete actions; ``None`` and 0 when nothing is held out). Every rank
        computes it on the whole set (an FSDP forward is a collective); rank 0 records it."""
        from ..evaluation import heldout_action_loss

        return heldout_action_loss(policy, self.data.heldout_batches(self.batch_size),
                                   discrete=self.data.num_actions is not None, device=self.device,
                                   autocast_dtype=self.autocast_dtype)

    def _fully_shard(self, module, actor):
        from ..modules.sharding import fully_shard_actor

        if not self.dist.enabled:
            raise UsageError("--fsdp shards the model across torchrun processes; run it under "
                             "`torchrun --nproc_per_node N` (N >= 2), or drop --fsdp.")
        if actor is None or not hasattr(actor, "backbone"):
            raise UsageError("--fsdp needs a LaMo actor (an LM backbone to shard); this script has none.")
        from torch.distributed.device_mesh import init_device_mesh

        mesh = init_device_mesh(self.device.type, (self.dist.world_size,))
        try:
            units = fully_shard_actor(actor, mesh=mesh)
        except ValueError as err:
            raise UsageError(f"--fsdp: {err}") from None
        self.print(f"FSDP: {len(units)} sharded units over {self.dist.world_size} processes")
        return module

    @functools.cached_property
    def _source(self) -> dict | None:
        return source_revision()  # git, once per run: the header is written at every save

    def header(self, params: dict[str, int], extra: dict) -> dict:
        cfg = self.cfg
        return {
            "algorithm": self.algorithm,
            "config": {**cfg.to_dict(), "name": f"{self.display_name} {cfg.env} ratio {cfg.ratio:g} seed {cfg.seed}",
                       "resolved_device": str(self.device), "targets_parsed": self.targets, "task": self.task.name,
                       "env_id": self.task.env_id, "return_scale": self.data.return_scale,
                       "autocast_dtype": None if self.autocast_dtype is None else str(self.autocast_dtype),
                       "distributed": {"world_size": self.dist.world_size, "backend": self.dist.backend,
                                       "strategy": ("fsdp" if cfg.fsdp else "ddp") if self.dist.enabled else None,
                                       "batch_size_per_rank": self.batch_size,
                                       "rank_seeds": [rank_seed(cfg.seed, r) for r in range(self.dist.world_size)]},
                       "seeds": {"train": cfg.seed, "data_generation": cfg.data_seed,
                                 "eval_episode_seed_rule": "1e6*(seed+1) + round*episodes + j",
                                 "first_eval_episode_seed": eval_episode_seed(cfg.seed, 0, cfg.eval_episodes)},
                       "versions": versions(), "source": self._source, "hardware": hardware()},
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
        if self.run is not None:
            self.run.close()
        torch.set_num_threads(self._threads_before)
        self.dist.destroy()
        if results["finished"] and self.dist.is_main:
            d = results["score_detail"]
            print(f"score {results['score']:.1f} (best target {d['best_target']:g}; per target "
                  + ", ".join(f"{k}: {v:.1f}" for k, v in d["per_target"].items())
                  + (f"; {d['capped_note']}" if d.get("capped_note") else "")
                  + f") | wall {time.perf_counter() - self.t_start:.0f} s | {self.run_path}")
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
