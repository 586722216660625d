"""``python -m torchrl_lamo.datasets`` command line.

    python -m torchrl_lamo.datasets train-policy hopper [--steps N] [--seed S]
    python -m torchrl_lamo.datasets generate hopper-medium [--transitions N] [--seed S] [--out DIR]
    python -m torchrl_lamo.datasets generate kitchen-partial [--transitions N]   # scripted Kitchen controller
                                                 # (also kitchen-complete, kitchen-mixed)
    python -m torchrl_lamo.datasets kitchen-controller [--episodes 20]   # its subtasks per episode
    python -m torchrl_lamo.datasets info hopper-medium
    python -m torchrl_lamo.datasets controller-card breakout [--episodes 20]   # Atari behaviour card
"""
from __future__ import annotations

import argparse
import json
import sys

from .._utils.cli_args import ArgumentParser, nonneg_float, nonneg_int, positive_int, seed_int, unit_ratio


def main(argv=None) -> int:
    parser = ArgumentParser(prog="python -m torchrl_lamo.datasets", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="cmd", required=True)

    g = sub.add_parser("generate", help="generate a medium dataset from the committed behaviour policy")
    g.add_argument("name", help="hopper-medium, halfcheetah-medium, walker2d-medium, reacher2d-medium, breakout-medium, "
                                "pong-medium, qbert-medium, kitchen-complete, kitchen-partial or kitchen-mixed")
    g.add_argument("--transitions", type=positive_int, default=None,
                   help="minimum transitions (whole episodes; default 1,000,000; Kitchen: the Minari port's size, partial 136,950); any other "
                        "size (or a --seed other than 0) is written under its own id, "
                        "torchrl_lamo/<task>/medium-<N>-seed<S>-v0, never under the canonical "
                        "torchrl_lamo/<task>/medium-v0 (kitchen: torchrl_lamo/kitchen/scripted-<kind>-...)")
    g.add_argument("--seed", type=seed_int, default=0)
    g.add_argument("--out", default=None, help="Minari datasets root (default $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    g.add_argument("--policy", default=None, help="a policy .safetensors instead of the committed one")
    g.add_argument("--num-envs", type=positive_int, default=32)
    g.add_argument("--workers", type=nonneg_int, default=0,
                   help="step the envs in worker processes (gymnasium AsyncVectorEnv); the data are the same")

    t = sub.add_parser("train-policy", help="train (or resume) a SAC behaviour policy to D4RL-medium level")
    t.add_argument("task", help="hopper, halfcheetah, walker2d or reacher2d")
    t.add_argument("--steps", type=positive_int, default=1_000_000, help="max environment steps")
    t.add_argument("--seed", type=seed_int, default=0)
    t.add_argument("--workdir", default=None, help="checkpoint/log folder (default runs/behavior/<task>)")
    t.add_argument("--out-dir", default=None, help="where the actor + card go (default: the package's policies/)")
    t.add_argument("--eval-every", type=positive_int, default=2500)
    t.add_argument("--eval-episodes", type=positive_int, default=20)
    t.add_argument("--threads", type=positive_int, default=1)
    t.add_argument("--logger", default="csv", choices=["none", "csv", "tensorboard", "wandb", "mlflow"],
                   help="torchrl logger for the SAC scalars, under <workdir>/logs (log.csv is written too)")
    t.add_argument("--export-closest", action="store_true",
                   help="fallback: export the evaluated snapshot closest to the band instead of training")

    c = sub.add_parser("controller-card", help="evaluate an Atari RAM controller and write its card (policies/)")
    c.add_argument("task", help="breakout, qbert or pong")
    c.add_argument("--episodes", type=positive_int, default=20)
    c.add_argument("--seed", type=seed_int, default=10_000, help="reset seeds seed*10**6 + k")
    c.add_argument("--out", default=None, help="card path (default torchrl_lamo/data_making/policies/<task>-medium.json)")

    k = sub.add_parser("kitchen-controller", help="run the scripted Kitchen controller: subtasks per episode")
    k.add_argument("--episodes", type=positive_int, default=20)
    k.add_argument("--seed", type=seed_int, default=0, help="reset seeds seed*10**6 + k (those of generate)")
    k.add_argument("--noise", type=nonneg_float, default=0.05, help="action noise std (the generator's)")

    i = sub.add_parser("info", help="where a dataset resolves, its size, mean return and normalised score")
    i.add_argument("name")
    i.add_argument("--ratio", type=unit_ratio, default=1.0)
    i.add_argument("--seed", type=seed_int, default=0)

    args = parser.parse_args(argv)
    state: dict = {}
    _sigint_raises()  # before the first heavy import (torch, gymnasium): a Ctrl-C there is one line too
    if args.cmd == "generate":
        _term_raises_interrupt()
    try:
        if args.cmd == "generate":
            from .generate import MAX_NUM_ENVS

            if args.num_envs > MAX_NUM_ENVS:  # before any env is made: thousands exhaust memory
                print(f"error: --num-envs {args.num_envs}: must be <= {MAX_NUM_ENVS}.", file=sys.stderr)
                return 2
        return _run(args, state)
    except KeyboardInterrupt as err:  # SIGINT; GenerationInterrupted: SIGTERM
        code = getattr(err, "exit_code", 130)
        what = "SIGINT" if code == 130 else "SIGTERM" if code == 143 else f"signal {code - 128}"
        if args.cmd != "generate":
            print(f"interrupted ({what}){': ' + str(err) if str(err) else '.'}", file=sys.stderr)
        elif "path" in state:
            print(f"interrupted ({what}) after the dataset was complete: {state['path']} is in place "
                  "(`python -m torchrl_lamo.datasets info` on it shows its summary).", file=sys.stderr)
        else:
            print(f"interrupted ({what}): nothing was written to the datasets root (the staging folder was "
                  "removed); run the same command again to start over.", file=sys.stderr)
        return code


def _sigint_raises() -> None:
    """SIGINT raises :class:`GenerationInterrupted` (exit 130), wherever the command was started.

    A shell starts a background job (``cmd &``) with SIGINT ignored, and Python then never raises
    ``KeyboardInterrupt``: ``kill -INT`` would be lost and a generation run to the end (the trainer
    stops on SIGINT wherever it was started, so these commands do too). A subclass, not
    ``KeyboardInterrupt`` itself: CPython flags a plain ``KeyboardInterrupt`` that leaves code run
    through ``PyRun_String`` (as extensions do while they are imported) as unhandled, and ends the
    process by SIGINT (exit -2) even after this command caught it and said so."""
    import signal
    import threading

    from ..datasets.errors import GenerationInterrupted

    def on_int(signum, frame):
        raise GenerationInterrupted("", 130)

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, on_int)


def _term_raises_interrupt() -> None:
    """SIGTERM unwinds like Ctrl-C (staging folders and env workers cleaned up), exit 143."""
    import signal

    from ..datasets.errors import GenerationInterrupted

    def on_term(signum, frame):
        raise GenerationInterrupted(signal.Signals(signum).name, 128 + signum)

    signal.signal(signal.SIGTERM, on_term)


def _run(args, state: dict) -> int:
    from ..envs.tasks import get_task

    try:
        if args.cmd == "generate":
            from .generate import generate_dataset

            path = generate_dataset(args.name, transitions=args.transitions, seed=args.seed, out=args.out,
                                    policy_file=args.policy, num_envs=args.num_envs, workers=args.workers)
            state["path"] = path
            from ..datasets.frame_buffer import make_replay_buffer

            rb = make_replay_buffer(str(path), task=get_task(args.name))
            print(json.dumps({"path": str(path), **{k: v for k, v in rb.info().items() if k != "kept_episode_ids"}}, indent=2))
        elif args.cmd == "train-policy":
            from .sac import train_policy

            if args.export_closest:
                from .sac import export_closest_snapshot

                res = export_closest_snapshot(args.task, workdir=args.workdir, out_dir=args.out_dir,
                                              eval_episodes=args.eval_episodes, seed=args.seed)
                print(json.dumps({k: v for k, v in res.items() if k != "eval_history"}, indent=2, default=str))
                return 0
            res = train_policy(args.task, steps=args.steps, seed=args.seed, workdir=args.workdir, logger=args.logger,
                               out_dir=args.out_dir, eval_every=args.eval_every,
                               eval_episodes=args.eval_episodes, num_threads=args.threads)
            print(json.dumps({k: v for k, v in (res or {}).items() if k != "eval_history"}, indent=2, default=str))
        elif args.cmd == "controller-card":
            from .atari_controllers import write_controller_card

            card = write_controller_card(args.task, episodes=args.episodes, seed=args.seed, out=args.out)
            print(json.dumps(card["eval"], indent=2))
        elif args.cmd == "kitchen-controller":
            from .kitchen_controller import evaluate_controller

            if args.episodes < 1:
                raise ValueError(f"--episodes {args.episodes}: must be >= 1")
            print(json.dumps(evaluate_controller(args.episodes, seed=args.seed, noise=args.noise), indent=2))
        elif args.cmd == "info":
            from ..datasets.frame_buffer import make_replay_buffer

            rb = make_replay_buffer(args.name, ratio=args.ratio, seed=args.seed)
            info = rb.info()
            info["kept_episode_ids"] = f"{len(info['kept_episode_ids'])} ids"
            print(json.dumps(info, indent=2))
    except (ValueError, FileNotFoundError, FileExistsError, RuntimeError, ImportError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
