"""examples/online_lamo.py (issue 27 item 2): ODT-style online fine-tuning of a LaMo policy.

Fast: hindsight relabelling of a stored trajectory, the buffer's eviction and segments, the
masked loss, bad flags as one line. Slow: the smoke command writes both phases; a SIGINT in the
online phase, then --resume, gives the unbroken run's online scores, losses and final weights.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from torchrl_lamo.trainer.online import MaskedOnlineDTLoss, TrajectoryReplayBuffer, relabel_return_to_go, \
    split_rollout

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "online_lamo.py"
COMMON = ["--preset", "smoke", "--threads", "1", "--no-progress"]
# 5 rollouts of 40 env steps, 2 updates each, after 4 offline steps: 14 steps, evaluations at 4, 8, 12, 14.
RUN = COMMON + ["--online-env-steps", "200", "--generate-transitions", "5000"]


def _script():
    name = "online_lamo_under_test"
    if name not in sys.modules:  # dataclasses look their module up while the file runs
        spec = importlib.util.spec_from_file_location(name, SCRIPT)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


def _buffer(capacity=3, K=4):
    return TrajectoryReplayBuffer(capacity, context_len=K, batch_size=64, return_scale=10.0, max_ep_len=1000,
                                  generator=torch.Generator().manual_seed(0))


def _traj(n, obs_dim=2, act_dim=1, value=0.0):
    return (torch.full((n, obs_dim), value), torch.full((n, act_dim), 0.5), torch.arange(1.0, n + 1),
            torch.arange(n))


# ---------------------------------------------------------------- fast
def test_hindsight_relabelling_is_the_reward_cumsum():
    """The stored return-to-go of an online trajectory is, at each step, the sum of the rewards it
    received from that step on (by hand), divided by the return scale."""
    rewards = torch.tensor([1.0, -2.0, 3.5, 0.25, 10.0])
    by_hand = [sum(rewards[t:].tolist()) for t in range(5)]  # 12.75, 11.75, 13.75, 10.25, 10.0
    assert relabel_return_to_go(rewards).tolist() == pytest.approx(by_hand)
    buf = _buffer(capacity=4)
    obs, act, _, ts = _traj(5)
    buf.add_online(obs, act, rewards, ts)
    stored = buf.trajectories()[-1]["return_to_go"].reshape(-1)
    assert stored.tolist() == pytest.approx([v / 10.0 for v in by_hand])
    assert buf.online_returns == pytest.approx([by_hand[0]])


def test_buffer_keeps_the_best_offline_and_evicts_the_oldest():
    """Offline: the `capacity` best returns, lowest first; online trajectories replace the oldest
    (the worst offline ones first), as ODT's buffer; the checkpoint round-trips."""
    buf = _buffer(capacity=3)
    data = TensorDict({"observation": torch.arange(10.0).reshape(10, 1).expand(10, 2).clone(),
                       "action": torch.zeros(10, 1), "return_to_go": torch.zeros(10, 1),
                       "timestep": torch.arange(10)}, batch_size=[10])
    lengths, returns = torch.tensor([2, 3, 1, 4]), torch.tensor([5.0, 1.0, 9.0, 3.0])
    assert buf.add_offline(data, lengths, returns) == 3
    firsts = [float(t["observation"][0, 0]) for t in buf.trajectories()]
    assert firsts == [6.0, 0.0, 5.0]  # returns 3, 5, 9 (episode 1, return 1, dropped)
    buf.add_online(*_traj(2, value=-1.0))
    firsts = [float(t["observation"][0, 0]) for t in buf.trajectories()]
    assert firsts == [-1.0, 0.0, 5.0]  # the return-3 one went first
    import io

    f = io.BytesIO()
    torch.save(buf.state_dict(), f)
    f.seek(0)
    sd = torch.load(f, weights_only=True)  # what the trainer's checkpoint load does
    again = _buffer(capacity=3)
    again.load_state_dict(sd)
    again.add_online(*_traj(2, value=-2.0))
    assert [float(t["observation"][0, 0]) for t in again.trajectories()] == [-1.0, -2.0, 5.0]
    torch.testing.assert_close(again.sample(5), _clone_sample(sd))


def _clone_sample(sd):
    b = _buffer(capacity=3)
    b.load_state_dict(sd)
    b.add_online(*_traj(2, value=-2.0))
    return b.sample(5)


def test_segments_are_left_padded_windows_of_one_trajectory():
    buf = _buffer(capacity=5, K=4)
    buf.add_online(*_traj(2, value=1.0))
    buf.add_online(*_traj(6, value=2.0))
    s = buf.sample(200)
    assert s.batch_size == torch.Size([200, 4])
    for b in range(200):
        m = s["mask"][b]
        n = int(m.sum())
        assert m.tolist() == [False] * (4 - n) + [True] * n
        assert (s["observation"][b][~m] == 0).all() and (s["timestep"][b][~m] == 0).all()
        ts = s["timestep"][b][m]
        assert (ts[1:] - ts[:-1] == 1).all()  # consecutive steps of one trajectory
        v = s["observation"][b][m][:, 0]
        assert (v == v[0]).all() and float(v[0]) in (1.0, 2.0)


def test_split_rollout_cuts_at_done():
    T = 6
    done = torch.tensor([[False, True, False, False, True, False], [False] * T]).unsqueeze(-1)
    batch = TensorDict({"observation": torch.arange(12.0).reshape(2, T, 1), "action": torch.zeros(2, T, 1),
                        "step_count": torch.tensor([[0, 1, 0, 1, 2, 0], [3, 4, 5, 6, 7, 8]]).unsqueeze(-1),
                        "next": {"reward": torch.ones(2, T, 1), "done": done}}, batch_size=[2, T])
    pieces = split_rollout(batch)
    assert [(len(p["reward"]), p["done"]) for p in pieces] == [(2, True), (3, True), (1, False), (6, False)]
    assert pieces[1]["timestep"].tolist() == [0, 1, 2]


def test_masked_loss_ignores_padding():
    """Padding steps change nothing of the loss (TorchRL's OnlineDTLoss alone averages them in)."""
    from torchrl_lamo import LaMoActor, LaMoConfig, make_probabilistic_actor

    actor = LaMoActor(LaMoConfig(obs_dim=3, act_dim=2, backbone="gpt2-tiny", pretrained=False, seed=0,
                                 stochastic=True, lora_dropout=0.0)).eval()
    loss = MaskedOnlineDTLoss(make_probabilistic_actor(actor), target_entropy=-2.0)
    g = torch.Generator().manual_seed(0)
    td = TensorDict({"observation": torch.randn(2, 4, 3, generator=g), "action": torch.rand(2, 4, 2, generator=g),
                     "return_to_go": torch.randn(2, 4, 1, generator=g), "timestep": torch.arange(4).expand(2, 4),
                     "mask": torch.tensor([[False, True, True, True]] * 2)}, batch_size=[2, 4])
    other = td.clone()
    other["action"][:, 0] = 0.99  # only a padded step differs
    torch.manual_seed(0)
    a = loss(td)["loss_log_likelihood"]
    torch.manual_seed(0)
    b = loss(other)["loss_log_likelihood"]
    assert torch.isfinite(a) and a == b


@pytest.mark.parametrize("args, words", [
    (["--frames-per-rollout", "41"], ["--frames-per-rollout 41", "--num-envs 2"]),
    (["--online-env-steps", "100"], ["--online-env-steps 100", "multiple of 40"]),
    (["--online-eval-every", "50"], ["--online-eval-every 50", "multiple"]),
    (["--steps", "7"], ["--steps 7", "derived"]),
    (["--updates-per-rollout", "0"], ["--updates-per-rollout 0", ">= 1"]),
    (["--init-from", "/nonexistent/run"], ["--init-from /nonexistent/run", "offline_lamo.py"]),
    (["--init-from", "/nonexistent/run", "--offline-steps", "3"], ["--init-from", "--offline-steps"]),
    (["--online-target", "nan"], ["--online-target", "finite"]),
])
def test_bad_flags_are_one_line(args, words, capsys, tmp_path):
    from torchrl_lamo.trainer.config import cli

    mod = _script()
    with pytest.raises(SystemExit) as exc:
        cli(mod.main, COMMON + args + ["--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2, err
    assert err.startswith("error: ") and len(err.splitlines()) == 1, err
    for w in words:
        assert w in err, err
    assert not (tmp_path / "run").exists()  # refused before any work


def test_init_from_a_run_of_another_script_is_refused(capsys, tmp_path):
    from torchrl_lamo.trainer.config import cli

    run = tmp_path / "bc-run"
    run.mkdir()
    (run / "results.json").write_text(json.dumps({"algorithm": "bc", "config": {}}))
    (run / "checkpoint.safetensors").write_bytes(b"")
    with pytest.raises(SystemExit) as exc:
            cli(_script().main, COMMON + ["--init-from", str(run), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert exc.value.code == 2 and "'bc'" in err and len(err.splitlines()) == 1, err


# ---------------------------------------------------------------- slow: the real command line
@pytest.fixture(scope="module")
def cli_env(tmp_path_factory):
    root = tmp_path_factory.mktemp("online-data")
    return {**os.environ, "MINARI_DATASETS_PATH": str(root / "minari"), "TORCHRL_LAMO_CACHE": str(root / "cache"),
            "OMP_WAIT_POLICY": "PASSIVE", "PYTHONUNBUFFERED": "1", "HF_HUB_OFFLINE": "1"}


def _run(args, env, timeout=400):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)


def _weights(out: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(out / "checkpoint.safetensors"))


@pytest.fixture(scope="module")
def unbroken(cli_env, tmp_path_factory):
    out = tmp_path_factory.mktemp("online") / "unbroken"
    r = _run(RUN + ["--out", out], cli_env)
    assert r.returncode == 0, r.stderr[-3000:]
    return out


@pytest.mark.slow
def test_smoke_command_writes_both_phases(cli_env, tmp_path):
    """The issue's 'done when' command, as typed (default online budget of the smoke preset)."""
    out = tmp_path / "smoke"
    r = _run(COMMON + ["--generate-transitions", "5000", "--out", out], cli_env)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())  # strict JSON
    assert res["finished"] and res["status"] == "finished"
    assert res["offline"]["steps"] == 4 and res["offline"]["source"] == "trained here"
    assert isinstance(res["offline"]["score"], float)
    on = res["online"]
    assert on["env_steps"] == on["total_env_steps"] == 120 and on["rollouts"] == 3
    assert [s["online_env_steps"] for s in on["scores"]] == [0, 80, 120]
    assert all(isinstance(s["score"], float) for s in on["scores"])
    assert on["env_steps_per_s"] > 0 and on["online_trajectories_added"] >= 6
    assert on["final_score"] == on["scores"][-1]["score"]


@pytest.mark.slow
def test_sigint_in_the_online_phase_then_resume_equals_the_unbroken_run(unbroken, cli_env, tmp_path):
    out = tmp_path / "broken"
    p = subprocess.Popen([sys.executable, str(SCRIPT), *map(str, RUN + ["--out", out])], cwd=ROOT, env=cli_env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.monotonic() + 400
        # Step 6 logged: the next step starts with rollout 1 (online phase, between evaluations).
        while time.monotonic() < t_end and p.poll() is None:
            log = next(iter(out.rglob("train/loss_log_likelihood.csv")), None) if out.exists() else None
            lines = [ln for ln in log.read_text().splitlines() if ln.strip()] if log is not None else []
            if lines and int(lines[-1].split(",")[0]) >= 6:
                break
            time.sleep(0.01)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err[-3000:]
    stopped = json.loads((out / "results.json").read_text())
    assert stopped["status"] == "stopped" and 6 < stopped["train"]["steps"] < 14, stopped["train"]
    r = _run(["--resume", out, "--threads", "1", "--no-progress"], cli_env)
    assert r.returncode == 0, r.stderr[-3000:]
    got, ref = (json.loads((d / "results.json").read_text()) for d in (out, unbroken))
    assert got["finished"]
    assert got["online"]["scores"] == ref["online"]["scores"]
    assert got["offline"] == ref["offline"]
    assert got["train_log"] == ref["train_log"]
    assert got["online"]["episode_returns"] == ref["online"]["episode_returns"]
    strip = [{k: v for k, v in row.items() if k != "wall_s"} for row in got["online"]["rollout_log"]]
    assert strip == [{k: v for k, v in row.items() if k != "wall_s"} for row in ref["online"]["rollout_log"]]
    a, b = _weights(out), _weights(unbroken)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
