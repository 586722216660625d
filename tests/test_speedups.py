"""The CPU speed-ups of issue 26 compute what they replace: the out-of-place LoRA add (values and
gradients of peft's stock forward), LoRA merged for evaluation (same actions, training weights back
bit for bit), fused AdamW (the for-each update to float tolerance), and the training losses with all
of them equal those without."""

import pytest
import torch

from tensordict import TensorDict

from torchrl_lamo import LaMoActor, LaMoLoss
from torchrl_lamo.evaluation import Evaluator
from torchrl_lamo.modules.backbones import load_backbone
from torchrl_lamo.modules.backbones.kernels import use_out_of_place_lora_add
from torchrl_lamo.modules.backbones.lora import merged_lora
from torchrl_lamo.trainer.optim import make_optimizer, optimizer_record


def _nonzero_lora_b(module, seed=0):
    """peft starts B at zero (LoRA adds nothing): give every adapter a real update."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if "lora_B" in name:
                p.copy_(0.3 * torch.randn(p.shape, generator=gen))


def _graph_names(t):
    seen, todo, names = set(), [t.grad_fn], set()
    while todo:
        fn = todo.pop()
        if fn is None or fn in seen:
            continue
        seen.add(fn)
        names.add(type(fn).__name__)
        todo.extend(f for f, _ in fn.next_functions)
    return names


def test_out_of_place_lora_add_equals_peft_forward_and_gradients():
    backbone = load_backbone("gpt2-tiny", pretrained=False, seed=0)
    backbone.set_finetune_mode("lora", lora_rank=4, lora_alpha=8, lora_dropout=0.1)
    lm = backbone.lm
    _nonzero_lora_b(lm)
    layer = lm.transformer.h[0].attn.c_attn
    x0 = torch.randn(3, 7, backbone.hidden_size)

    def run():
        torch.manual_seed(5)  # the same LoRA-dropout mask in both runs
        x = x0.clone().requires_grad_(True)
        out = layer(x)
        (out * torch.linspace(-1, 1, out.shape[-1])).sum().backward()
        grads = {n: p.grad.clone() for n, p in layer.named_parameters() if p.grad is not None}
        layer.zero_grad(set_to_none=True)
        return out.detach(), x.grad, grads, _graph_names(out)

    assert use_out_of_place_lora_add(lm, out_of_place=False) == len(lm.transformer.h)  # peft's own variant
    stock = run()
    assert "CopySlices" in stock[3]  # peft's in-place add on the Conv1D view
    assert use_out_of_place_lora_add(lm) == len(lm.transformer.h)
    ours = run()
    assert "CopySlices" not in ours[3]
    torch.testing.assert_close(ours[0], stock[0], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(ours[1], stock[1], rtol=1e-6, atol=1e-6)
    assert ours[2].keys() == stock[2].keys() == {"base_layer.bias", "lora_A.default.weight", "lora_B.default.weight"}
    for name in ours[2]:
        torch.testing.assert_close(ours[2][name], stock[2][name], rtol=1e-6, atol=1e-6)
    assert layer.base_layer.weight.grad is None  # frozen
    # and the function itself: base + B A x * alpha / r (eval: no dropout)
    layer.eval()
    with torch.no_grad():
        A, B = layer.lora_A["default"].weight, layer.lora_B["default"].weight_as_blockdiagonal_matrix()
        torch.testing.assert_close(layer(x0), layer.base_layer(x0) + 2.0 * x0 @ A.T @ B.T, rtol=1e-5, atol=1e-5)


def test_injected_gpt2_lora_uses_the_out_of_place_add():
    backbone = load_backbone("gpt2-tiny", pretrained=False, seed=0)
    backbone.set_finetune_mode("lora", lora_rank=4, lora_alpha=8)
    assert use_out_of_place_lora_add(backbone.lm) == 0  # already swapped by inject_lora


@pytest.fixture
def actor():
    a = LaMoActor.from_pretrained("gpt2-tiny", obs_dim=11, act_dim=3, pretrained=False, seed=0)
    _nonzero_lora_b(a)
    with torch.no_grad():
        a.action_head.fc2.weight.mul_(20.0)
    return a.eval()


def _context(B=6, K=5, obs_dim=11, act_dim=3):
    gen = torch.Generator().manual_seed(1)
    return TensorDict(
        observation=torch.randn(B, K, obs_dim, generator=gen), action=torch.randn(B, K, act_dim, generator=gen),
        return_to_go=torch.randn(B, K, 1, generator=gen), timestep=torch.arange(K).expand(B, K).clone(),
        mask=torch.ones(B, K, dtype=torch.bool), batch_size=[B, K])


def test_merged_lora_same_actions_and_weights_back_bit_for_bit(actor):
    before = {k: v.clone() for k, v in actor.state_dict().items()}
    ptrs = {n: p.data_ptr() for n, p in actor.named_parameters()}
    td = _context()
    with torch.no_grad():
        plain = actor(td.clone())["action_pred"]
        with merged_lora(actor) as merged:
            assert merged
            c_attn = actor.backbone.lm.transformer.h[0].attn.c_attn
            assert c_attn.merged and not torch.equal(c_attn.base_layer.weight, before[_key(actor, c_attn)])
            fused = actor(td.clone())["action_pred"]
    assert plain.abs().max() > 0.1
    torch.testing.assert_close(fused, plain, rtol=1e-5, atol=1e-5)
    after = actor.state_dict()
    assert after.keys() == before.keys()
    assert all(torch.equal(after[k], before[k]) for k in before)  # trainable and frozen, bitwise
    assert {n: p.data_ptr() for n, p in actor.named_parameters()} == ptrs  # the same tensors
    assert not any(getattr(m, "merged", False) for m in actor.modules())


def _key(actor, module):
    name = next(n for n, m in actor.named_modules() if m is module)
    return f"{name}.base_layer.weight"


def test_merged_lora_refuses_grad_and_skips_what_it_cannot_merge(actor):
    with pytest.raises(RuntimeError, match="no_grad"):
        with merged_lora(actor):
            pass
    with torch.no_grad():
        with merged_lora(torch.nn.Linear(2, 2).eval()) as merged:  # no LoRA layer
            assert not merged
        actor.cast_frozen_(torch.bfloat16)  # bf16-stored frozen weights: not exact, left unmerged
        with merged_lora(actor) as merged:
            assert not merged


def test_evaluator_rows_record_the_merge_and_episodes_match(actor):
    kw = dict(targets=[3600], episodes=2, context_len=4, obs_loc=torch.zeros(11), obs_scale=torch.ones(11),
              max_episode_steps=12, seed=3)
    rows = {}
    for merge in (False, True):
        ev = Evaluator("hopper", merge_lora=merge, **kw)
        rows[merge], td = ev.evaluate(actor, return_rollout=True)
        ev.close()
        rows[merge, "actions"] = td["action"]
    assert rows[True][0]["lora_merged"] and not rows[False][0]["lora_merged"]
    torch.testing.assert_close(rows[True, "actions"], rows[False, "actions"], rtol=1e-4, atol=1e-4)
    for a, b in zip(rows[True][0]["episodes"], rows[False][0]["episodes"]):
        assert a["length"] == b["length"] and a["return"] == pytest.approx(b["return"], rel=1e-4, abs=1e-4)


def _adam_run(fused, steps=4):
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.GELU(), torch.nn.Linear(16, 2))
    opt = make_optimizer(model.parameters(), lr=1e-2, weight_decay=0.1, eps=1e-6, fused=fused)
    gen = torch.Generator().manual_seed(1)
    for _ in range(steps):
        loss = model(torch.randn(32, 8, generator=gen)).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model, opt


def test_fused_adamw_equals_default_to_float_tolerance():
    fused, opt_f = _adam_run(None)  # auto: fused on fp32 CPU parameters
    plain, opt_p = _adam_run(False)
    assert optimizer_record(opt_f) == {"class": "AdamW", "implementation": "fused"}
    assert optimizer_record(opt_p)["implementation"] != "fused"
    start = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.GELU(), torch.nn.Linear(16, 2))
    moved = 0.0
    for pf, pp, p0 in zip(fused.parameters(), plain.parameters(), start.parameters()):
        torch.testing.assert_close(pf, pp, rtol=0, atol=1e-6)
        moved = max(moved, float((pp - p0).abs().max()))
    assert moved > 1e-3  # the steps moved the weights (atol is far below the update)


def test_fused_adamw_falls_back_on_mixed_dtypes():
    params = [torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(3, dtype=torch.float64))]
    assert optimizer_record(make_optimizer(params, 1e-3, 0.0))["implementation"] != "fused"
    with pytest.raises(ValueError, match="fused AdamW"):
        make_optimizer(params, 1e-3, 0.0, fused=True)


def _train_losses(speedups: bool, steps=3):
    actor = LaMoActor.from_pretrained("gpt2-tiny", obs_dim=4, act_dim=2, pretrained=False, seed=0)
    if not speedups:
        use_out_of_place_lora_add(actor.backbone.lm, out_of_place=False)
    loss_fn = LaMoLoss(actor)
    opt = make_optimizer(actor.parameters(), 1e-3, 1e-4, fused=None if speedups else False)
    torch.manual_seed(11)  # the same batches and dropout masks in both runs
    losses = []
    for _ in range(steps):
        B, K = 4, 5
        td = TensorDict(observation=torch.randn(B, K, 4), action=torch.randn(B, K, 2),
                        return_to_go=torch.randn(B, K, 1), timestep=torch.arange(K).expand(B, K).clone(),
                        mask=torch.ones(B, K, dtype=torch.bool), batch_size=[B, K])
        loss = loss_fn(td)["loss_action"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    return losses


def test_training_losses_equal_with_and_without_the_speedups():
    fast, slow = _train_losses(True), _train_losses(False)
    assert len(set(slow)) == len(slow)  # the loss moves from step to step
    assert fast == pytest.approx(slow, rel=1e-5, abs=1e-6)
