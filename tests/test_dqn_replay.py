"""DQN-replay files (the bucket's layout, written here in tmp_path) load into the frame buffer through
TorchRL's ``AtariDQNExperienceReplay(download=False)``; docs/atari.md, "DQN-replay files".

The test writes Dopamine's replay-buffer conventions itself: three zero transitions before every
episode, a terminal flag on its last step, a circular buffer whose ``add_count`` may wrap, and an
unfinished episode at the end; the expected frames, actions, rewards and returns-to-go are
computed here from the arrays written, not read back from the code under test.
"""
from __future__ import annotations

import gzip
import io
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_lamo.datasets import FrameReplayBuffer
from torchrl_lamo.datasets.dqn_replay import DQNReplayError, complete_episodes
from torchrl_lamo.datasets.errors import DatasetCorruptError
from torchrl_lamo.datasets.frame_buffer import load_dqn_replay
from torchrl_lamo.trainer.config import UserError

PAD = 3  # Dopamine pads stack_size - 1 = 3 zero transitions before each episode


def _write(folder: Path, name: str, ckpt: int, arr) -> None:
    buf = io.BytesIO()
    np.save(buf, np.asarray(arr))
    with gzip.open(folder / f"{name}_ckpt.{ckpt}.gz", "wb") as f:
        f.write(buf.getvalue())


def make_checkpoint(rng, lengths, tail: int = 0, head: int = 0):
    """Rows of one checkpoint: ``head`` rows of an episode begun earlier (no padding, ends with a
    terminal), then padded episodes of ``lengths``, then ``tail`` rows of an unfinished one.
    Returns the arrays and the real episodes (frames, actions, rewards) in written order."""
    obs, act, rew, term, episodes = [], [], [], [], []

    def real(n, ends):
        f = rng.integers(1, 256, (n, 84, 84), dtype=np.uint8)
        a = rng.integers(0, 4, n).astype(np.int32)
        r = rng.choice([0.0, 1.0, -1.0], n).astype(np.float32)
        t = np.zeros(n, np.uint8)
        t[-1] = ends
        obs.append(f), act.append(a), rew.append(r), term.append(t)
        return f, a.astype(np.int64), r

    def pad():
        obs.append(np.zeros((PAD, 84, 84), np.uint8)), act.append(np.zeros(PAD, np.int32))
        rew.append(np.zeros(PAD, np.float32)), term.append(np.zeros(PAD, np.uint8))

    if head:
        real(head, 1)
    for n in lengths:
        pad()
        episodes.append(real(n, 1))
    if tail:
        pad()
        real(tail, 0)
    return [np.concatenate(x) for x in (obs, act, rew, term)], episodes


def write_run(root: Path, checkpoints: dict, game="Breakout", run=1, add_counts=None) -> Path:
    folder = root / game / str(run) / "replay_logs"  # the bucket's folder names
    folder.mkdir(parents=True, exist_ok=True)
    for c, (obs, act, rew, term) in checkpoints.items():
        for name, arr in (("$store$_observation", obs), ("$store$_action", act), ("$store$_reward", rew),
                          ("$store$_terminal", term)):
            _write(folder, name, c, arr)
        n = (add_counts or {}).get(c, len(act))
        _write(folder, "add_count", c, np.array(n, dtype=np.int64))
        _write(folder, "invalid_range", c, (np.arange(n - 2, n + 3) % len(act)).astype(np.int64))
    return folder


@pytest.fixture
def no_network(monkeypatch):
    import socket

    def refuse(*a, **k):
        raise AssertionError("the DQN-replay bridge tried to reach the network")

    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr(socket.socket, "connect", refuse)


def _expected_rtg(rewards):
    return np.cumsum(rewards[::-1].astype(np.float64))[::-1]


def test_dqn_replay_files_load_with_frames_actions_rewards_boundaries_and_rtg(tmp_path, no_network):
    rng = np.random.default_rng(0)
    arrays0, eps0 = make_checkpoint(rng, [40, 75], tail=30, head=11)
    arrays1, eps1 = make_checkpoint(rng, [52, 9, 66], tail=0, head=0)
    write_run(tmp_path / "dqn", {0: arrays0, 1: arrays1})
    rb = FrameReplayBuffer.from_dqn_replay("Breakout/1", tmp_path / "dqn", context_len=8, batch_size=16)
    episodes = eps0 + eps1
    assert rb.task.name == "breakout" and rb.sampling == "lamo-atari" and rb.source == "dqn-replay"
    assert rb.episode_lengths.tolist() == [len(a) for _, a, _ in episodes]
    meta = rb.info()["dqn_replay"]
    assert meta["layout"] == "files" and meta["checkpoints"] == [0, 1] and meta["episodes"] == 5
    assert meta["incomplete_rows"] == 11 + 30 and meta["padding_rows"] == PAD * 6
    assert meta["rows"] == len(arrays0[1]) + len(arrays1[1])
    assert meta["reward_units"].startswith("clipped to [-1, 1]")  # every run records the units of its returns-to-go
    sd, row = rb.storage_data, 0
    for frames, actions, rewards in episodes:
        T = len(actions)
        rows = slice(row, row + T)
        np.testing.assert_array_equal(sd["action"][rows].numpy(), actions)
        np.testing.assert_array_equal(sd["timestep"][rows].numpy(), np.arange(T))
        np.testing.assert_allclose(sd["return_to_go"][rows, 0].numpy(), _expected_rtg(rewards), rtol=0, atol=1e-6)
        fi = sd["frame_index"][rows]
        np.testing.assert_array_equal(rb.frames[fi].numpy(), frames)
        assert int(rb.frames[fi[-1] + 1].max()) == 0  # no frame after a terminal in the files: zeros
        row += T
    np.testing.assert_allclose(rb.episode_returns.numpy(), [r.astype(np.float64).sum() for *_, r in episodes])
    # stacks at an episode start repeat its first real frame (the padding rows are gone)
    first = sd["frame_index"][0]
    np.testing.assert_array_equal(rb.frames[rb.stack_index(first, first)].numpy(), np.stack([eps0[0][0][0]] * 4))
    batch = rb.sample()
    assert batch["observation"].shape == (16, 8, 4, 84, 84) and bool(batch["mask"].all())
    # one checkpoint only; the cache is reused on the next load (same data)
    one = load_dqn_replay("Breakout/1", tmp_path / "dqn", checkpoints=[1])
    assert one.meta["episodes"] == 3 and one.transitions.shape[0] == 52 + 9 + 66
    again = FrameReplayBuffer.from_dqn_replay("Breakout/1", tmp_path / "dqn", context_len=8)
    assert torch.equal(again.storage_data["action"], sd["action"])


def test_a_wrapped_circular_buffer_is_read_from_its_cursor(tmp_path, no_network):
    """add_count > rows: the oldest row is at add_count % rows; an episode crossing the cursor is cut
    on both sides and dropped, never glued into one fake episode."""
    rng = np.random.default_rng(1)
    (obs, act, rew, term), eps = make_checkpoint(rng, [20, 30, 25])
    n, cursor = len(act), 40  # rows [40, n) are older than rows [0, 40)
    roll = lambda x: np.roll(x, cursor, axis=0)  # noqa: E731 - written order [40..n) then [0..40) in the file
    write_run(tmp_path / "dqn", {0: (roll(obs), roll(act), roll(rew), roll(term))}, add_counts={0: 3 * n + cursor})
    fd = load_dqn_replay("Breakout/1", tmp_path / "dqn")
    assert fd.meta["episodes"] == 3
    np.testing.assert_array_equal(fd.transitions["action"].numpy(), np.concatenate([a for _, a, _ in eps]))
    # the same rows read in file order (add_count == rows) cut an episode in two halves, both dropped
    write_run(tmp_path / "plain", {0: (roll(obs), roll(act), roll(rew), roll(term))})
    plain = load_dqn_replay("Breakout/1", tmp_path / "plain")
    assert plain.meta["episodes"] == 2 and plain.meta["incomplete_rows"] > 0


def test_torchrls_converted_folder_is_read_as_it_is(tmp_path, no_network):
    from torchrl.data.datasets import AtariDQNExperienceReplay

    rng = np.random.default_rng(2)
    arrays, eps = make_checkpoint(rng, [33, 44])
    raw = write_run(tmp_path / "raw", {3: arrays}, game="Pong", run=2)
    gz = {3: sorted(str(p) for p in raw.glob("*.gz"))}
    AtariDQNExperienceReplay._preproc_run(tmp_path / "torchrl" / "Pong" / "2" / "3", gz, 3)  # what its download leaves
    fd = load_dqn_replay("Pong/2", tmp_path / "torchrl", num_actions=6)
    assert fd.meta["layout"] == "torchrl" and fd.num_actions == 6 and fd.task.name == "pong"
    np.testing.assert_array_equal(fd.frames[fd.transitions["frame_index"]].numpy(),
                                  np.concatenate([f for f, _, _ in eps]))


def test_complete_episodes_rule():
    term = np.array([0, 0, 1, 0, 0, 0, 1, 0, 0, 1, 0, 0], bool)
    pad = np.array([0, 0, 0, 1, 1, 0, 0, 1, 0, 0, 1, 0], bool)
    # rows 0-2: no padding before (begun earlier); 3-6: padded episode 5..6; 7-9: padded 8..9; 10-11: unfinished
    assert complete_episodes(term, pad) == ([(5, 7), (8, 10)], 12 - 4)


@pytest.mark.parametrize("case", ["missing-root", "empty", "missing-file", "not-gzip", "bad-shape", "bad-id",
                                  "absent-checkpoint"])
def test_a_missing_or_malformed_root_is_a_one_line_error_naming_the_path(tmp_path, no_network, case):
    rng = np.random.default_rng(3)
    root = tmp_path / "dqn"
    dataset_id = "Breakout/1"
    if case == "missing-root":
        want = f"{root} does not exist"
    elif case == "empty":
        (root / "Breakout" / "1").mkdir(parents=True)
        want = f"{root / 'Breakout' / '1'} holds no DQN-replay checkpoint; pass the folder that holds Breakout/1/"
    else:
        folder = write_run(root, {0: make_checkpoint(rng, [12])[0]})
        if case == "missing-file":
            (folder / "$store$_terminal_ckpt.0.gz").unlink()
            want = r"checkpoint 0 in .* lacks \$store\$_terminal_ckpt.0.gz"
        elif case == "not-gzip":
            (folder / "$store$_reward_ckpt.0.gz").write_bytes(b"not a gzip file")
            want = r"could not read .*\$store\$_reward_ckpt.0.gz .*download checkpoint 0 again"
        elif case == "bad-shape":
            _write(folder, "$store$_action", 0, np.zeros(5, np.int32))
            want = r"\$store\$_action_ckpt.0.gz holds shape \(5,\) for 15 frames"
        elif case == "bad-id":
            dataset_id = "Breakout"
            want = "unknown DQN-replay dataset 'Breakout'; name it <Game>/<run>"
        else:
            want = r"checkpoints \[7\] are not in .* \(it holds 0\)"
    with pytest.raises(UserError) as err:
        FrameReplayBuffer.from_dqn_replay(dataset_id, root, checkpoints=[7] if case == "absent-checkpoint" else None)
    msg = str(err.value)
    assert "\n" not in msg
    if case in ("missing-root", "empty"):
        assert want in msg and isinstance(err.value, DQNReplayError)
    else:
        import re

        assert re.search(want, msg), msg
    if case in ("not-gzip", "bad-shape"):
        assert isinstance(err.value, DatasetCorruptError)


def test_no_complete_episode_is_an_error(tmp_path, no_network):
    rng = np.random.default_rng(4)
    write_run(tmp_path / "dqn", {0: make_checkpoint(rng, [], tail=20, head=15)[0]})
    with pytest.raises(DatasetCorruptError, match="holds no complete episode"):
        load_dqn_replay("Breakout/1", tmp_path / "dqn")


def test_the_trainers_dataset_flag_reads_dqn_replay_files(tmp_path, no_network):
    """``--dataset dqn-replay:ROOT/<Game>/<run>[@C,...]`` in the trainers' data step: the same rows as
    the Python bridge, the checkpoints chosen, the id recorded and pinned for --resume, and one-line
    refusals for another game, a malformed value and a missing folder."""
    from torchrl_lamo.envs import get_task
    from torchrl_lamo.trainer.data import DataChangedError, DataMismatchError, load_offline_data

    rng = np.random.default_rng(3)
    arrays0, eps0 = make_checkpoint(rng, [40, 75], tail=30, head=11)
    arrays1, eps1 = make_checkpoint(rng, [52, 9, 66])
    write_run(tmp_path / "dqn", {0: arrays0, 1: arrays1})
    kw = dict(ratio=1.0, seed=0, context_len=8, batch_size=4, progress=False)
    breakout = get_task("breakout")
    rb, info = load_offline_data(f"dqn-replay:{tmp_path}/dqn/Breakout/1", breakout, **kw)
    ref = FrameReplayBuffer.from_dqn_replay("Breakout/1", tmp_path / "dqn", context_len=8, batch_size=4,
                                            num_actions=4)
    assert torch.equal(rb.storage_data["action"], ref.storage_data["action"])
    assert rb.episode_lengths.tolist() == [len(a) for _, a, _ in eps0 + eps1]
    assert info["resolved"] == rb.dataset_id == "dqn-replay/Breakout/1" and info["env_check"]["matches"]
    assert rb.info()["dqn_replay"]["checkpoints"] == [0, 1] and rb.num_actions == 4
    one, _ = load_offline_data(f"dqn-replay:{tmp_path}/dqn/Breakout/1@1", breakout, **kw)
    assert one.episode_lengths.tolist() == [len(a) for _, a, _ in eps1]
    import torchrl_lamo.trainer.data as data_step

    def never(*a, **k):
        raise AssertionError("the files were converted before the resume check")

    with pytest.MonkeyPatch.context() as mp:  # the id is compared before any conversion
        mp.setattr(data_step, "load_dqn_replay", never)
        with pytest.raises(DataChangedError, match="resuming would mix two datasets"):
            load_offline_data(f"dqn-replay:{tmp_path}/dqn/Breakout/1", breakout, **kw,
                              pinned={"resolved_id": "torchrl_lamo/breakout/medium-v0"}, run_path=tmp_path / "run")
    with pytest.raises(DataMismatchError, match="holds Breakout data but --env is pong"):
        load_offline_data(f"dqn-replay:{tmp_path}/dqn/Breakout/1", get_task("pong"), **kw)
    for value, needle in ((f"dqn-replay:{tmp_path}/dqn/Breakout", "name the run folder"),
                          (f"dqn-replay:{tmp_path}/dqn/Breakout/1@x", "must be integers"),
                          (f"dqn-replay:{tmp_path}/dqn/Breakout/1@", "name the checkpoints after @"),
                          (f"dqn-replay:{tmp_path}/none/Breakout/1", "does not exist"),
                          (f"dqn-replay:{tmp_path}/dqn/Breakout/1@7", "are not in")):
        with pytest.raises(UserError, match=needle) as err:
            load_offline_data(value, breakout, **kw)
        assert "\n" not in str(err.value), err.value
