"""Worker of ``benchmarks/official_speed.py``: times training steps of the *official* LaMo code.

Run under the official code's own Python (a throwaway venv with its pins, see
``benchmarks/README.md``), never under this package's: it imports the official modules
from ``--official-dir`` at run time and nothing from ``torchrl_lamo``. No official code is
in this repository; this file only builds the official model and calls it.

What it builds (the configuration ``experiment-d4rl/run.sh`` trains):
``DecisionTransformer`` with ``--lora --mlp_embedding --adapt_mode --adapt_embed``,
GPT-2-small shape (``GPT2Config_LoRA()``'s defaults are GPT-2 small's config: 12 blocks,
width 768, vocab 50257; LoRA rank 16, alpha 32, dropout 0.1) with *random* weights (no
GPT-2 download offline: the official ``GPT2Config_LoRA.from_pretrained("gpt2")`` is
replaced by the same config built locally), Hopper sizes (obs 11, act 3, max_ep_len 1000),
batch B x K with a fixed synthetic batch (the same values as ``train_speed.py``'s
``_synthetic_batch``: same generator calls), a fixed [lm_batch, lm_len] token batch for
the language term, AdamW lr 1e-4 / wd 1e-5 / eps 1e-6 (``utils.get_optimizer`` puts every
trainable parameter in its second group: its first group's test for ``"transformers"`` in the
module type matches none of ``DecisionTransformer``'s children) and the LambdaLR warm-up.

Step variants (``{"cmd": "step", "variant": ...}``):

* ``no_lm``: the official step without the language forward: model forward, masked action
  MSE, zero_grad, backward, grad-norm clip 0.25, AdamW, scheduler (what
  ``SequenceTrainer.train_step`` does, minus its ``transformer_model(**batch)`` call);
* ``runsh``: ``SequenceTrainer.train_step()`` itself with ``co_training=False``, as ``run.sh``
  runs it: it computes the language forward (full [2, 1024, 50257] logits and the loss)
  and does not add it to the loss;
* ``lm``: ``SequenceTrainer.train_step()`` with ``co_training=True``, ``co_lambda=0.1``
  (``run_cotrain.sh``): the language term is trained.

Protocol: one JSON command per line on stdin, one ``@@R@@``-prefixed JSON reply per line on
the original stdout (everything the official code prints goes to stderr).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

OBS_DIM, ACT_DIM, MAX_EP_LEN = 11, 3, 1000  # Hopper


def _d4rl_dir(path: str) -> Path:
    p = Path(path).expanduser().resolve()
    for cand in (p / "experiment-d4rl", p):
        if (cand / "decision_transformer" / "models" / "decision_transformer.py").is_file():
            return cand
    raise SystemExit(f"--official-dir {path}: no experiment-d4rl/decision_transformer/models/decision_transformer.py "
                     "there (give the official LaMo checkout or its experiment-d4rl folder)")


def _synthetic_batch(B: int, K: int, seed: int = 0):
    """``train_speed._synthetic_batch``'s values (same generator calls) in the official layout:
    (states, actions, rewards, dones, rtg [B, K+1, 1], timesteps, mask) as its ``get_batch``
    returns them (float32 tensors, long timesteps, a float64 0/1 mask)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(B, K, dtype=torch.bool)
    for i in range(min(B, max(1, B // 8))):
        mask[i, : int(torch.randint(1, K, (1,), generator=g))] = False
    t0 = torch.randint(0, 900, (B, 1), generator=g)
    states = torch.randn(B, K, OBS_DIM, generator=g)
    actions = torch.rand(B, K, ACT_DIM, generator=g) * 2 - 1
    rtg = torch.rand(B, K, 1, generator=g) * 3.6
    timesteps = (t0 + torch.arange(K)).clamp_max(MAX_EP_LEN - 1)
    rewards = torch.zeros(B, K, 1)
    dones = torch.zeros(B, K, dtype=torch.long)
    rtg = torch.cat([rtg, torch.zeros(B, 1, 1)], dim=1)  # get_batch returns K+1 returns-to-go
    return states, actions, rewards, dones, rtg, timesteps, mask.double()


class OfficialStep:
    def __init__(self, args):
        import torch

        d4rl = _d4rl_dir(args.official_dir)
        sys.path.insert(0, str(d4rl))
        import loralib
        import decision_transformer.models.trajectory_gpt2_LoRA as lora_gpt2
        from decision_transformer.models.decision_transformer import DecisionTransformer
        from decision_transformer.training.seq_trainer import SequenceTrainer

        shape = dict(n_embd=32, n_layer=2, n_head=2, vocab_size=1000) if args.tiny else {}

        def local_config(cls, *a, **kw):  # GPT-2 small's config, built here (no hub download)
            return cls(**shape)

        lora_gpt2.GPT2Config_LoRA.from_pretrained = classmethod(local_config)

        torch.manual_seed(0)
        B, K = args.batch, args.context
        # run.sh's flags; pretrained_lm=None takes the official random-init LoRA branch
        self.variant = dict(
            pretrained_lm=None, lora=True, mlp_embedding=True, extend_positions=False,
            share_input_output_proj=False, dropout=0.1, co_training=False, co_lambda=0.1, fp16=False,
        )
        t0 = time.perf_counter()
        model = DecisionTransformer(
            args=self.variant, state_dim=OBS_DIM, act_dim=ACT_DIM, max_length=K, max_ep_len=MAX_EP_LEN,
            hidden_size=128, n_layer=3, n_head=1, n_inner=512, activation_function="relu", n_positions=1024,
            resid_pdrop=0.1, attn_pdrop=0.1, mlp_embedding=True,
        )
        # --adapt_mode --lora --adapt_embed: LoRA (+ LoRA-only biases), embeddings and heads train
        loralib.mark_only_lora_as_trainable(model, bias="lora_only")
        for name, p in model.named_parameters():
            if "embed" in name or "predict" in name:
                p.requires_grad = True
        self.build_s = time.perf_counter() - t0
        self.model = model
        self.trainable = [p for p in model.parameters() if p.requires_grad]
        self.opt = torch.optim.AdamW(self.trainable, lr=1e-4, weight_decay=1e-5, eps=1e-6)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lambda s: min((s + 1) / 2500, 1))
        self.batch = _synthetic_batch(B, K)
        cfg = model.transformer_model.config
        self.lm_len = min(args.lm_len, cfg.n_positions)
        g = torch.Generator().manual_seed(1)  # train_speed.py's language token batch
        ids = torch.randint(0, cfg.vocab_size, (args.lm_batch, self.lm_len), generator=g)
        self.lm_shape = tuple(ids.shape)
        lm_batch = {"input_ids": ids, "attention_mask": torch.ones_like(ids), "labels": ids}
        self.loss_fn = lambda s_hat, a_hat, r_hat, s, a, r: torch.mean((a_hat - a) ** 2)
        self.trainer = SequenceTrainer(
            args=self.variant, model=model, optimizer=self.opt, batch_size=B, get_batch=lambda *_a, **_k: self.batch,
            loss_fn=self.loss_fn, train_nlp_dataset=[lm_batch], eval_nlp_dataset=[lm_batch], scheduler=self.sched,
        )
        model.train()
        self.cfg = cfg
        self.counted = None
        try:
            sys.path.insert(0, str(Path(__file__).resolve().parent))
            import _common as C  # torch-only at import: fine under the official venv

            self.counter = C.ModelFlopCounter(model)
            self.counter.watch_decoder(model.transformer, cfg.n_layer, cfg.n_embd)
        except Exception as err:  # noqa: BLE001 - FLOP counting is best effort
            self.counter, self.counter_error = None, f"{type(err).__name__}: {err}"

    def info(self) -> dict:
        import numpy
        import torch
        import transformers

        try:
            from importlib.metadata import version

            lora_v = version("loralib")
        except Exception:  # noqa: BLE001
            lora_v = None
        n_total = sum(p.numel() for p in self.model.parameters())
        n_train = sum(p.numel() for p in self.trainable)
        n_backbone_train = sum(p.numel() for p in self.model.transformer_model.parameters() if p.requires_grad)
        return {
            "python": sys.version.split()[0], "executable": sys.executable,
            "versions": {"torch": torch.__version__, "transformers": transformers.__version__, "loralib": lora_v,
                         "numpy": numpy.__version__},
            "torch_threads": torch.get_num_threads(),
            "params": {"total": n_total, "trainable": n_train, "backbone_trainable": n_backbone_train},
            "config": {k: getattr(self.cfg, k) for k in ("n_embd", "n_layer", "n_head", "vocab_size", "n_positions",
                                                          "activation_function", "resid_pdrop", "attn_pdrop",
                                                          "embd_pdrop", "lora_attn_dim", "lora_attn_alpha",
                                                          "lora_dropout")},
            "lm_batch": list(self.lm_shape),
            "build_s": self.build_s,
            "max_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        }

    def _no_lm_step(self):
        import torch

        s, a, r, d, rtg, ts, mask = self.trainer.get_batch(self.trainer.batch_size)
        target = torch.clone(a)
        _, pred, _, _ = self.model.forward(s, a, r, rtg[:, :-1], ts, attention_mask=mask)
        keep = mask.reshape(-1) > 0
        loss = self.loss_fn(None, pred.reshape(-1, ACT_DIM)[keep], None, None, target.reshape(-1, ACT_DIM)[keep], None)
        self.opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 0.25)
        self.opt.step()
        return loss.detach().item()

    def step(self, variant: str, count: bool = False) -> dict:
        if variant not in ("no_lm", "runsh", "lm"):
            raise ValueError(f"unknown variant {variant!r}")
        self.variant["co_training"] = variant == "lm"
        flop = None
        if count and self.counter is not None:
            self.counter.reset()
            self.counter._on = True  # forward hooks only: the counted FLOP are the forward matmuls
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            loss = self._no_lm_step() if variant == "no_lm" else self.trainer.train_step()
            self.sched.step()  # Trainer.train_iteration steps the scheduler after each train_step
        finally:
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            if count and self.counter is not None:
                self.counter._on = False
                s = self.counter.summary()
                flop = {"forward_matmul": s["forward_matmul"], "attention_forward": s["attention_forward"],
                        "forward_total": s["forward_matmul"] + s["attention_forward"]}
        return {"variant": variant, "wall_s": wall, "cpu_s": cpu, "loss": float(loss), "forward_flop": flop,
                "loadavg": list(os.getloadavg())}


def main(argv=None):
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--official-dir", required=True)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--context", type=int, default=20)
    p.add_argument("--lm-batch", type=int, default=2)
    p.add_argument("--lm-len", type=int, default=1024)
    p.add_argument("--tiny", action="store_true", help="a tiny GPT-2 shape (smoke runs)")
    args = p.parse_args(argv)
    serve(args.threads, lambda: OfficialStep(args),
          lambda worker, cmd: worker.step(cmd["variant"], count=cmd.get("count", False)))


def serve(threads: int, make_worker, step) -> None:
    """The worker protocol, for this worker and ``official_speed.py``'s own: one JSON command per
    line on stdin (``step``, ``info``, ``quit``), one ``@@R@@`` JSON reply per line on the original
    stdout (what the timed code prints goes to stderr). ``step(worker, cmd)`` answers a ``step``."""
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    sys.stdout = sys.stderr  # the official code prints its model: keep the protocol stream clean

    def reply(obj):
        proto.write("@@R@@" + json.dumps(obj) + "\n")
        proto.flush()

    import torch

    torch.set_num_threads(threads)
    try:
        worker = make_worker()
    except BaseException as err:  # noqa: BLE001 - report, then exit non-zero
        reply({"error": f"{type(err).__name__}: {err}"})
        raise
    reply({"ready": True, **worker.info()})
    for line in sys.stdin:
        cmd = json.loads(line)
        try:
            if cmd["cmd"] == "step":
                reply(step(worker, cmd))
            elif cmd["cmd"] == "info":
                reply(worker.info())
            elif cmd["cmd"] == "quit":
                reply({"bye": True})
                break
            else:
                reply({"error": f"unknown command {cmd['cmd']!r}"})
        except Exception as err:  # noqa: BLE001
            reply({"error": f"{type(err).__name__}: {err}"})


if __name__ == "__main__":
    main()
