"""Training a behaviour policy for the "medium" datasets: SAC with TorchRL's own parts.

D4RL made its "medium" MuJoCo datasets by training SAC and stopping it early, at
about a third of expert performance, then rolling that policy out for 1M steps.
This module does the same on the gymnasium ``-v5`` environments, and on the package's own
sparse-reward ``torchrl_lamo/Reacher2d-v0`` (registered by importing :mod:`torchrl_lamo.envs`;
its band is a return of 30..42 of 100, a normalised score of about 36):

* environment: :class:`torchrl.envs.GymEnv` + ``DoubleToFloat``;
* actor: an MLP -> ``NormalParamExtractor`` -> :class:`~torchrl.modules.ProbabilisticActor`
  with a ``TanhNormal`` distribution; critic: two Q networks (:class:`~torchrl.modules.ValueOperator`);
* objective: :class:`torchrl.objectives.SACLoss` (learned temperature) with
  :class:`torchrl.objectives.SoftUpdate` target networks;
* data: :class:`torchrl.collectors.Collector` and a
  :class:`torchrl.data.ReplayBuffer` over a ``LazyTensorStorage``.

Training stops as soon as an evaluation (20 episodes of the *stochastic* policy,
the one that generates the data) has a mean return inside the task's medium band
(:attr:`torchrl_lamo.envs.Task.medium_band`). It is resumable: a checkpoint
(networks, optimisers, temperature, replay buffer, RNG states, log) is written
atomically every ``save_every`` frames (argument of ``train_policy``) and when the process gets SIGTERM/SIGINT,
so ``timeout 550 python -m torchrl_lamo.datasets train-policy hopper`` can be
repeated until it reports success. The result is the actor only, as safetensors,
plus a JSON card, under ``torchrl_lamo/data_making/policies/<task>-medium.*``
(:mod:`torchrl_lamo.data_making.behaviour` loads and rolls them out).

Reset seeds of every evaluation come from the seed plan,
:func:`torchrl_lamo._utils.seeds.behaviour_seed` (policy_eval, fresh, final, screening,
confirmation): disjoint streams. Every file is written atomically with
:mod:`torchrl_lamo._utils.io`; an unreadable policy, card, checkpoint or replay buffer
raises :class:`~torchrl_lamo.datasets.errors.DatasetCorruptError` naming the file.

Long because one resumable SAC run is one object (``_SACRun``): its checkpoint holds every part it
builds (networks, optimisers, temperature, replay buffer, RNG, log), so building, restoring,
training and saving stay side by side; the snapshot export at the end is ~50 lines that could move
to a file of its own.
"""
from __future__ import annotations

import csv
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .._utils.io import atomic_safetensors, atomic_torch_save, atomic_write_json
from .._utils.rng import rng_state, set_rng_state
from .._utils.runtime import num_threads as _num_threads
from .._utils.seeds import behaviour_seed
from ..datasets._staging import move_into_place, remove_stale_staging, staging_dir
from ..datasets.errors import DatasetCorruptError, reason, safe_torch_load
from ..envs.tasks import Task, get_task
from .behaviour import HIDDEN, POLICY_DIR, BatchedPolicy, evaluate_policy, load_policy, make_actor_net, write_policy_card

__all__ = ["SACSettings", "train_policy", "export_closest_snapshot"]


def _build(task: Task, seed: int):
    from tensordict.nn import TensorDictModule
    from torchrl.envs import DoubleToFloat, GymEnv, TransformedEnv
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
    from torchrl.objectives import SACLoss

    env = TransformedEnv(GymEnv(task.env_id), DoubleToFloat())
    env.set_seed(seed)
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec.shape[-1]
    net = make_actor_net(obs_dim, act_dim)
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=env.action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": env.action_spec.space.low, "high": env.action_spec.space.high},
        return_log_prob=False,
    )
    qnet = ValueOperator(
        MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=list(HIDDEN), activation_class=nn.ReLU),
        in_keys=["observation", "action"],
    )
    loss = SACLoss(actor, qnet, num_qvalue_nets=2, loss_function="l2", alpha_init=1.0, target_entropy="auto")
    loss.make_value_estimator(gamma=0.99)
    return env, net, actor, loss, obs_dim, act_dim


_CKPT_KEYS = ("loss", "opt_actor", "opt_q", "opt_alpha", "rng", "state")


def _load_checkpoint(path: Path) -> dict:
    """Read a training checkpoint without unpickling code (tensors, numbers, strings only)."""
    fix = (f"it is corrupt or was written by an older torchrl_lamo; move its folder aside ({path.parent}) to "
           "restart training, or pass another --workdir")
    ck = safe_torch_load(path, "SAC checkpoint", fix)
    missing = [k for k in _CKPT_KEYS if not isinstance(ck, dict) or k not in ck]
    if missing or not isinstance(ck["state"], dict) or "frames" not in ck["state"]:
        raise DatasetCorruptError(f"the SAC checkpoint {path} is not a checkpoint of this trainer "
                                  f"(missing {missing or ['state.frames']}); {fix}")
    return ck


@dataclass(frozen=True)
class SACSettings:
    """How one behaviour-policy training runs (the keyword arguments of :func:`train_policy`)."""

    steps: int = 1_000_000
    seed: int = 0
    eval_every: int = 2500
    eval_episodes: int = 20
    save_every: int = 10_000
    init_random_frames: int = 5000
    frames_per_batch: int = 100
    batch_size: int = 256
    lr: float = 3e-4
    band: tuple[float, float] | None = None
    eval_every_near: int = 500
    near_fraction: float = 0.8
    logger: str = "csv"
    confirm_episodes: int = 50


def train_policy(
    task_name: str,
    steps: int = 1_000_000,
    seed: int = 0,
    workdir: str | os.PathLike | None = None,
    out_dir: str | os.PathLike | None = None,
    eval_every: int = 2500,
    eval_episodes: int = 20,
    save_every: int = 10_000,
    init_random_frames: int = 5000,
    frames_per_batch: int = 100,
    batch_size: int = 256,
    lr: float = 3e-4,
    band: tuple[float, float] | None = None,
    num_threads: int = 1,
    eval_every_near: int = 500,
    near_fraction: float = 0.8,
    logger: str = "csv",
    confirm_episodes: int = 50,
) -> dict:
    """Train (or resume training) a SAC behaviour policy until an evaluation lands
    in the medium band or ``steps`` environment steps are done.

    Evaluations run every ``eval_every`` steps, and every ``eval_every_near`` steps
    once the last evaluation reached ``near_fraction`` of the band's lower edge, so
    a fast-improving policy is not stepped over the (narrow) band. An evaluation in
    the band is confirmed by ``confirm_episodes`` fresh episodes before stopping.

    Returns a summary dict; on success the actor (safetensors) and card (JSON) are
    written to ``out_dir`` (default: the package's ``policies/`` folder).
    """
    task = get_task(task_name)
    cfg = SACSettings(steps=steps, seed=seed, eval_every=eval_every, eval_episodes=eval_episodes,
                      save_every=save_every, init_random_frames=init_random_frames,
                      frames_per_batch=frames_per_batch, batch_size=batch_size, lr=lr, band=band,
                      eval_every_near=eval_every_near, near_fraction=near_fraction, logger=logger,
                      confirm_episodes=confirm_episodes)
    workdir = Path(workdir or Path("runs") / "behavior" / task.name)
    out_dir = Path(out_dir) if out_dir is not None else POLICY_DIR
    with _num_threads(num_threads):
        run = _SACRun(task, cfg, workdir, out_dir)
        return run.result if run.finished else run.train()


class _SACRun:
    """One chunk of a resumable SAC training: the parts (built, or restored from the workdir's
    checkpoint), then :meth:`train`, a TorchRL collector loop read top to bottom."""

    def __init__(self, task: Task, cfg: SACSettings, workdir: Path, out_dir: Path):
        from torchrl.data import LazyTensorStorage, ReplayBuffer
        from torchrl.objectives import SoftUpdate

        self.task, self.cfg, self.workdir, self.out_dir = task, cfg, workdir, out_dir
        self.band = tuple(cfg.band) if cfg.band is not None else task.medium_band
        workdir.mkdir(parents=True, exist_ok=True)
        self.ckpt_path, self.rb_dir, self.log_path = (workdir / "checkpoint.pt", workdir / "replay_buffer",
                                                       workdir / "log.csv")
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        self.env, self.net, self.actor, self.loss, _, _ = _build(task, cfg.seed)
        self.updater = SoftUpdate(self.loss, tau=0.005)
        loss = self.loss
        self.opt_actor = torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=cfg.lr)
        self.opt_q = torch.optim.Adam(loss.qvalue_network_params.flatten_keys().values(), lr=cfg.lr)
        self.opt_alpha = torch.optim.Adam([loss.log_alpha], lr=cfg.lr)
        ck = _load_checkpoint(self.ckpt_path) if self.ckpt_path.exists() else None
        # the buffer capacity is fixed at the first chunk (a resumed run may pass another `steps`)
        capacity = ck["state"].get("buffer_size", min(cfg.steps, 1_000_000)) if ck else min(cfg.steps, 1_000_000)
        self.rb = ReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=cfg.batch_size)
        self.state = {"frames": 0, "updates": 0, "wall_s": 0.0, "evals": [], "done": False,
                      "next_eval": cfg.eval_every, "buffer_size": capacity}
        if ck is not None:
            self._restore(ck, capacity)

    def _restore(self, ck: dict, capacity: int) -> None:
        self.loss.load_state_dict(ck["loss"])
        self.opt_actor.load_state_dict(ck["opt_actor"])
        self.opt_q.load_state_dict(ck["opt_q"])
        self.opt_alpha.load_state_dict(ck["opt_alpha"])
        set_rng_state(ck["rng"])
        self.state = ck["state"]
        self.state.setdefault("buffer_size", capacity)
        if self.rb_dir.exists():
            try:
                self.rb.loads(self.rb_dir)
            except Exception as err:
                raise DatasetCorruptError(
                    f"could not read the SAC replay buffer {self.rb_dir} ({reason(err)}); move the folder "
                    f"{self.workdir} aside to restart training, or pass another --workdir") from err
        print(f"[train-policy] resumed {self.task.name} at {self.state['frames']} frames ({len(self.rb)} in buffer)")

    @property
    def finished(self) -> bool:
        return bool(self.state.get("done"))

    @property
    def result(self) -> dict:
        print(f"[train-policy] {self.task.name} already finished: {self.state.get('result')}")
        return self.state.get("result", {})

    def save_checkpoint(self) -> None:
        remove_stale_staging(self.workdir)
        with staging_dir(self.workdir, "replay_buffer") as tmp:
            self.rb.dumps(tmp / "rb")
            move_into_place(tmp / "rb", self.rb_dir, replace=True)
        atomic_torch_save({"loss": self.loss.state_dict(), "opt_actor": self.opt_actor.state_dict(),
                           "opt_q": self.opt_q.state_dict(), "opt_alpha": self.opt_alpha.state_dict(),
                           "rng": rng_state(), "state": self.state}, self.ckpt_path)

    def update(self, n: int) -> dict:
        """``n`` gradient steps of SAC (one per collected frame); the last step's scalars."""
        for _ in range(n):
            out = self.loss(self.rb.sample())
            for opt in (self.opt_q, self.opt_actor, self.opt_alpha):
                opt.zero_grad(set_to_none=True)
            (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
            for opt in (self.opt_q, self.opt_actor, self.opt_alpha):
                opt.step()
            self.updater.step()
            self.state["updates"] += 1
        return {"alpha": float(out["alpha"].detach()), "loss_q": float(out["loss_qvalue"].detach()),
                "loss_actor": float(out["loss_actor"].detach())}

    def evaluate(self, metrics: dict, log: "_CsvLog", tlogger) -> tuple[dict, np.ndarray, bool]:
        """The scheduled evaluation, logged: ``(its entry, the returns, whether it is confirmed in the band)``."""
        from tqdm.auto import tqdm

        cfg, state, band = self.cfg, self.state, self.band
        rets = evaluate_policy(BatchedPolicy(self.net), self.task.env_id, cfg.eval_episodes,
                               seed=behaviour_seed("policy_eval", cfg.seed))
        ev = {"frames": state["frames"], "mean": float(rets.mean()), "std": float(rets.std()), "wall_s": state["wall_s"]}
        near = ev["mean"] >= cfg.near_fraction * band[0]
        state["next_eval"] = state["frames"] + (cfg.eval_every_near if near else cfg.eval_every)
        state["evals"].append(ev)
        _save_snapshot(self.net, self.workdir, state["frames"])
        log.write(state, ev, metrics, tlogger)
        tqdm.write(f"[train-policy] {self.task.name} frames={state['frames']} eval {ev['mean']:.1f} ± {ev['std']:.1f}")
        if not band[0] <= ev["mean"] <= band[1]:
            return ev, rets, False
        # 20 episodes of a high-variance policy are noisy (Hopper: std ~800, so the
        # standard error is ~180): confirm on fresh seeds before stopping
        conf = evaluate_policy(BatchedPolicy(self.net), self.task.env_id, cfg.confirm_episodes,
                               seed=behaviour_seed("confirmation", cfg.seed, state["frames"]))
        ev["confirm_mean"], ev["confirm_episodes"] = float(conf.mean()), int(cfg.confirm_episodes)
        tqdm.write(f"[train-policy] confirmation ({cfg.confirm_episodes} episodes): {conf.mean():.1f}")
        return ev, rets, bool(band[0] <= conf.mean() <= band[1])

    def train(self) -> dict:
        """Collect, update, evaluate and checkpoint until the band, ``steps``, or a signal."""
        from tqdm.auto import tqdm
        from torchrl.collectors import Collector

        from .._utils.loggers import make_logger

        cfg, state, task = self.cfg, self.state, self.task
        stop = {"flag": False, "signum": None}

        def _handler(signum, frame):
            stop["flag"], stop["signum"] = True, signum

        old_handlers = {s: signal.signal(s, _handler) for s in (signal.SIGTERM, signal.SIGINT)}
        collector = Collector(self.env, self.actor, frames_per_batch=cfg.frames_per_batch,
                              total_frames=max(cfg.steps - state["frames"], cfg.frames_per_batch),
                              init_random_frames=max(0, cfg.init_random_frames - state["frames"]),
                              auto_register_policy_transforms=False)
        # Every scalar also goes to a torchrl logger (curves); log.csv stays the card's compact log.
        tlogger = make_logger(cfg.logger, self.workdir, f"sac-{task.name}-seed{cfg.seed}")
        log = _CsvLog(self.log_path)
        result = None
        pbar = tqdm(total=cfg.steps, initial=state["frames"], desc=f"SAC {task.name}", unit="step", smoothing=0.05)
        t_last, last_save, metrics = time.time(), state["frames"], {}
        try:
            for batch in collector:  # same process: the collector acts with the live actor
                self.rb.extend(batch.reshape(-1).cpu())
                n = batch.numel()
                state["frames"] += n
                if state["frames"] >= cfg.init_random_frames:
                    metrics = self.update(n)
                now = time.time()
                state["wall_s"] += now - t_last
                t_last = now
                pbar.update(n)
                if metrics:
                    pbar.set_postfix(alpha=f"{metrics['alpha']:.3f}",
                                     last_eval=state["evals"][-1]["mean"] if state["evals"] else None)
                if state["frames"] >= state["next_eval"]:
                    ev, rets, confirmed = self.evaluate(metrics, log, tlogger)
                    if confirmed:
                        result = write_policy_card(task, self.net, state, ev, cfg.seed, self.out_dir, rets, self.band)
                        state["done"], state["result"] = True, result
                        self.save_checkpoint()
                        break
                if state["frames"] - last_save >= cfg.save_every:
                    self.save_checkpoint()
                    last_save = state["frames"]
                if stop["flag"]:
                    tqdm.write("[train-policy] interrupted: saving checkpoint")
                    break
                if state["frames"] >= cfg.steps:
                    break
        finally:
            if not state.get("done"):
                self.save_checkpoint()
            pbar.close()
            log.close()
            collector.shutdown()
            for s, h in old_handlers.items():
                signal.signal(s, h)
        if stop["flag"] and not state.get("done"):
            # The checkpoint is on disk: stop with the signal's exit code, never as a finished command
            # (a script chaining train-policy and generate must not go on as if the policy existed).
            from ..datasets.errors import GenerationInterrupted

            name = signal.Signals(stop["signum"]).name
            raise GenerationInterrupted(f"train-policy stopped by {name} at {state['frames']} env steps, checkpoint "
                                        f"saved in {self.workdir}; run the same command again to continue",
                                        128 + stop["signum"])
        return result or {"frames": state["frames"], "done": False,
                          "last_eval": state["evals"][-1] if state["evals"] else None}


class _CsvLog:
    """``log.csv`` (one row per evaluation, appended across chunks) and the torchrl logger's scalars."""

    def __init__(self, path: Path):
        new = not path.exists()
        self.file = open(path, "a", newline="")
        self.writer = csv.writer(self.file)
        if new:
            self.writer.writerow(["frames", "updates", "wall_s", "eval_mean", "eval_std", "alpha", "loss_q",
                                  "loss_actor"])

    def write(self, state: dict, ev: dict, metrics: dict, tlogger) -> None:
        self.writer.writerow([state["frames"], state["updates"], round(state["wall_s"], 1), ev["mean"], ev["std"],
                              metrics.get("alpha"), metrics.get("loss_q"), metrics.get("loss_actor")])
        self.file.flush()
        if tlogger is not None:
            for k, v in {"eval/return_mean": ev["mean"], "eval/return_std": ev["std"],
                         "train/updates": state["updates"], **{f"train/{m}": x for m, x in metrics.items()}}.items():
                tlogger.log_scalar(k, float(v), step=state["frames"])

    def close(self) -> None:
        self.file.close()


def _save_snapshot(net, workdir: Path, frames: int) -> Path:
    """Keep the actor of every evaluation (~280 KB each) in ``workdir/snapshots``."""
    path = workdir / "snapshots" / f"actor_{frames:08d}.safetensors"
    atomic_safetensors(net.state_dict(), path)
    return path


def export_closest_snapshot(task_name: str, workdir=None, out_dir=None, eval_episodes: int = 20,
                            seed: int = 0, screen_episodes: int = 50, window: float = 600.0) -> dict:
    """Fallback when training stepped over the band (or a noisy evaluation stopped it
    early): evaluate every actor snapshot whose logged 20-episode mean lies within
    ``window`` of the band centre on ``screen_episodes`` fresh episodes, and export
    the one whose screened mean is closest to the centre. Its card records the
    selection, the screen and a fresh ``eval_episodes`` evaluation.
    """
    task = get_task(task_name)
    workdir = Path(workdir or Path("runs") / "behavior" / task.name)
    out_dir = Path(out_dir) if out_dir is not None else POLICY_DIR
    ck = _load_checkpoint(workdir / "checkpoint.pt")
    state = ck["state"]
    band = task.medium_band
    centre = 0.5 * (band[0] + band[1])
    snaps = {int(p.stem.split("_")[1]): p for p in (workdir / "snapshots").glob("actor_*.safetensors")}
    evals = [e for e in state["evals"] if e["frames"] in snaps and abs(e["mean"] - centre) <= window]
    if not evals:
        raise FileNotFoundError(f"no actor snapshot in {workdir / 'snapshots'} with a logged mean within "
                                f"{window} of {centre}")
    screened = []
    for e in sorted(evals, key=lambda e: e["frames"]):
        pol = load_policy(task, snaps[e["frames"]])
        r = evaluate_policy(pol, task.env_id, screen_episodes, seed=behaviour_seed("screening", seed))
        screened.append({"frames": e["frames"], "logged_mean": e["mean"], "screen_mean": float(r.mean()),
                         "screen_std": float(r.std())})
        print(f"[export] snapshot {e['frames']}: logged {e['mean']:.1f}, {screen_episodes}-episode "
              f"{r.mean():.1f} ± {r.std():.1f}")
    best = min(screened, key=lambda d: abs(d["screen_mean"] - centre))
    e = next(x for x in state["evals"] if x["frames"] == best["frames"])
    pol = load_policy(task, snaps[e["frames"]])
    final_seed = behaviour_seed("final", seed)
    rets = evaluate_policy(pol, task.env_id, eval_episodes, seed=final_seed)
    st = dict(state)
    st["frames"], st["wall_s"] = e["frames"], e["wall_s"]
    st["updates"] = max(0, e["frames"] - 5000)
    info = write_policy_card(task, pol.net, st, e, seed, out_dir, rets, band, eval_seed=final_seed,
                   note="closest snapshot to the band")
    info["selection"] = {
        "rule": f"snapshot whose {screen_episodes}-episode mean (reset seeds {behaviour_seed('screening', seed)}..) "
                f"is closest "
                f"to the band centre {centre}, among snapshots logged within {window} of it",
        "chosen_frames": e["frames"],
        "screen": screened,
        "training_frames_total": state["frames"],
    }
    info["eval_history"] = state["evals"]
    atomic_write_json(out_dir / f"{task.name}-medium.json", info)
    return info
