"""Atari "medium" data: documented RAM-reading controllers, mixed with epsilon-random actions.

Long because the RAM map below, the controllers that read it and the episodes they record are
checked against each other, and read together (one file of ~440 lines on purpose).

The paper's Atari data (d4rl-atari: slices of DQN replay) can no longer be downloaded, and a
DQN or PPO agent does not reach a medium level in a few CPU hours here, so the behaviour
policies are small hand-written controllers that read the emulator RAM (the positions the
game keeps in its 128 bytes of RAM) and play through the same preprocessed env as evaluation
(:func:`torchrl_lamo.envs.atari.make_atari_env`). With probability ``epsilon`` a step takes a
uniformly random action instead; ``epsilon`` is chosen so that the return lands at about the
d4rl-atari medium level (Breakout ~100 raw points, Pong ~0, Qbert a few thousand). The policy
sees the RAM, the dataset stores the frames: the learner must infer the same positions from pixels.

* **Breakout** (RAM 72 paddle x, 99 ball x, 101 ball y, ball y = 0 while no ball is in play):
  FIRE when no ball is in play; while the ball falls, aim at the x where it will reach the
  paddle (ball y 182), extrapolated from its last move with reflections off the side walls
  (ball x in [57, 200]); else follow the ball x. The paddle centre is RAM x + 9 in ball
  coordinates; RIGHT if the target is more than 3 to the right, LEFT if more than 3 to the left,
  else NOOP.
* **Pong** (RAM 51 own paddle y, 54 ball y): move the paddle centre (RAM y + 6.5) towards the
  ball: LEFT (down) if the ball is more than 4 below, RIGHT (up) if more than 4 above, else NOOP.
* **Qbert** (RAM 43/67 Q*bert's x/y, 21 cube-colour bytes, 106 + r the kind of the enemy in row
  band r, 43 + r its x, 69 the snake's column: see "Q*bert's RAM" below): while Q*bert stands on a
  cube, jump (up-right, down-right, up-left or down-left; never off the pyramid) to the neighbour
  nearest, in jumps, to a cube still of the round's start colour, at a large cost for a cube that
  Coily is on or can reach in one jump (a smaller one for two), a small bonus for Sam's cube; a
  disc (once a side and round) when every cube is worse. NOOP in the air and during the frozen
  end-of-round flash. It plays level 1 (one hop a cube, 4 rounds) only: with epsilon 0 it clears
  those (~15,000 points) and then loses its lives on level 2, whose cubes need two hops.

Episode ``k`` of a dataset with seed ``s`` resets with seed ``s * 10**6 + k`` and draws its
epsilon coin flips and random actions from ``numpy.random.default_rng([s, k])``, so every
episode replays exactly from its recorded seed. The card of each controller (its settings, its
return over 20 episodes and the command that reproduces it) is committed as
``torchrl_lamo/data_making/policies/<game>-medium.json``
(``python -m torchrl_lamo.datasets controller-card breakout``).
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .._utils.io import atomic_write_json
from ..envs.tasks import Task, get_task

__all__ = ["RamController", "CONTROLLERS", "get_controller", "run_episode", "collect_atari_episodes",
           "evaluate_controller", "write_controller_card", "controller_card_path", "generate_atari_dataset"]

_POLICIES = Path(__file__).resolve().parent / "policies"


# ---------------------------------------------------------------------- Q*bert's RAM
# Found by stepping ALE/Qbert-v5 (this env, no no-ops) with known jumps and diffing the RAM, and by
# matching RAM values with sprite pixels of the RGB screen (a few thousand frames of play):
# * pyramid: 6 rows, row r = 0 (top) .. 5 has cubes c = 0..r from the left. On screen a cube's
#   "column" h = 2c - r (-5..5) sets its x, about 78 + 12 h.
# * Q*bert: RAM 43 = x, RAM 67 = y; standing on (r, c), y = 25 + 28 r and x = 77 + 12 h, + 4 if
#   h > 0 (16, not 17, at (5, 0)): read after walking Q*bert over all 21 cubes. Both move on
#   every step of a jump (~8 agent steps; the last one reaches the cube a step before the game
#   counts the landing), so "standing" = y on a row value and x within 1 of that cube's.
# * cube colours: one byte per cube, row by row, left to right (_QBERT_TILES). Round 1 starts at
#   148, a flipped cube reads 26; round 2 starts at 26; so "to flip" = the colour all 21 cubes share
#   at the start of the round. Each address changed, with a +25 reward, when Q*bert landed on its
#   cube (and changed back when Sam jumped on it). When a round is won all 21 cycle through colours
#   for ~40 steps (+100 a step) while the game is frozen.
# * enemies: one enemy per row band; for rows 1..5, RAM 106 + r holds the kind of the enemy drawn in
#   band r and, for the balls and Sam, RAM 43 + r its x. Kinds seen: 102 = Coily (the purple ball,
#   and the snake it hatches into at the bottom: deadly), 196 = Sam (green, reverts cubes, +300 when
#   caught); 0, 4, 6, 68, 255 drew no sprite in the band. The snake's x is not in RAM 43 + r: RAM 69
#   holds its column as 5 + h (checked against the purple pixels); it keeps the last snake's value
#   while the next purple ball falls, so both places count as Coily when RAM 69 is set.
# * actions (the minimal set): 2 UP = up-right, 3 RIGHT = down-right, 4 LEFT = up-left,
#   5 DOWN = down-left; a jump off the pyramid loses a life, except onto the two discs, left of
#   (4, 0) by up-left and right of (4, 4) by up-right, which carry Q*bert to the top (once a round).
#   A direction held while the game is frozen (the end-of-round flash) is taken when it resumes.
_QBERT_TILES = ((21,), (52, 54), (83, 85, 87), (98, 100, 102, 104), (1, 3, 5, 7, 9), (32, 34, 36, 38, 40, 42))
_QBERT_X, _QBERT_Y, _QBERT_ENEMY_KIND, _QBERT_SNAKE_COLUMN = 43, 67, 106, 69
_QBERT_COILY, _QBERT_SAM = 102, 196
_QBERT_ACTIONS = {2: (-1, 0), 3: (1, 1), 4: (-1, -1), 5: (1, 0)}  # action -> (d row, d cube)
_QBERT_CUBES = tuple((r, c) for r in range(6) for c in range(r + 1))
_QBERT_DISCS = frozenset({(3, -1), (3, 4)})  # the off-pyramid spots the discs wait at


def _qbert_on(rc) -> bool:
    return 0 <= rc[0] <= 5 and 0 <= rc[1] <= rc[0]


def qbert_moves(cube) -> list[tuple[int, tuple[int, int]]]:
    """``(action, target)`` of the jumps from ``cube`` that do not fall off (the disc jumps included)."""
    out = []
    for a, (dr, dc) in _QBERT_ACTIONS.items():
        t = (cube[0] + dr, cube[1] + dc)
        if _qbert_on(t) or t in _QBERT_DISCS:
            out.append((a, t))
    return out


_QBERT_NEIGHBOURS = {rc: tuple(t for _, t in qbert_moves(rc) if _qbert_on(t)) for rc in _QBERT_CUBES}


def _qbert_distance(start, goals) -> int:
    """Jumps from ``start`` to the nearest cube of ``goals`` (breadth-first over the 21 cubes)."""
    seen, frontier, d = {start}, [start], 0
    while frontier:
        if any(rc in goals for rc in frontier):
            return d
        frontier = [n for rc in frontier for n in _QBERT_NEIGHBOURS.get(rc, ()) if n not in seen and not seen.add(n)]
        d += 1
    return 99


def _qbert_cube_at(row: int, h: float) -> tuple[int, int] | None:
    """The cube of row ``row`` nearest to screen column ``h`` (``None`` off the pyramid)."""
    rc = (row, int(round((h + row) / 2)))
    return rc if _qbert_on(rc) else None


def _qbert_standing_x(rc) -> int:
    h = 2 * rc[1] - rc[0]
    return 77 + 12 * h + (4 if h > 0 else 0)


def qbert_decode(ram: np.ndarray) -> dict:
    """Q*bert's game state from the RAM (addresses above): ``cube`` (row, cube) while Q*bert stands
    on one (``None`` in the air), ``colours`` {cube: colour byte}, ``coily`` and ``sam`` (lists of
    the cubes they may be on), ``disc`` (the disc spot Q*bert is riding from, else ``None``)."""
    x, y = int(ram[_QBERT_X]), int(ram[_QBERT_Y])
    cube = None
    if (y - 25) % 28 == 0 and 0 <= (y - 25) // 28 <= 5:
        rc = _qbert_cube_at((y - 25) // 28, (x - 78) / 12)
        if rc is not None and abs(x - _qbert_standing_x(rc)) <= 1:
            cube = rc
    colours = {(r, c): int(ram[a]) for r, row in enumerate(_QBERT_TILES) for c, a in enumerate(row)}
    coily, sam = [], []
    for r in range(1, 6):
        kind = int(ram[_QBERT_ENEMY_KIND + r])
        if kind not in (_QBERT_COILY, _QBERT_SAM):
            continue
        places = [_qbert_cube_at(r, (int(ram[_QBERT_X + r]) - 78) / 12)]
        if kind == _QBERT_COILY and ram[_QBERT_SNAKE_COLUMN]:
            places.append(_qbert_cube_at(r, int(ram[_QBERT_SNAKE_COLUMN]) - 5))
        (coily if kind == _QBERT_COILY else sam).extend(rc for rc in places if rc is not None)
    # riding a disc: beside the pyramid (x left of (4, 0)'s 29 or right of (4, 4)'s 129) above row 5
    disc = None
    if y < 150 and (x <= 20 or x >= 137):
        disc = (3, -1) if x <= 20 else (3, 4)
    return {"cube": cube, "colours": colours, "coily": coily, "sam": sam, "disc": disc}


@dataclass
class RamController:
    """A RAM-reading controller of one game with epsilon-random actions (see the module docstring)."""

    game: str
    epsilon: float
    params: dict = field(default_factory=dict)

    def act(self, ram: np.ndarray, rng: np.random.Generator, num_actions: int) -> int:
        # the coin is always flipped, so the RNG stream does not depend on the state
        explore = rng.random() < self.epsilon
        random_action = int(rng.integers(num_actions))
        greedy = getattr(self, f"_{self.game}")(ram)
        return random_action if explore else greedy

    # ------------------------------------------------------------------ games
    def _breakout(self, ram: np.ndarray) -> int:
        p = self.params
        bx, by, px = float(ram[99]), float(ram[101]), float(ram[72])
        prev = getattr(self, "_prev", None)
        vx, vy = (bx - prev[0], by - prev[1]) if (prev is not None and by != 0) else (0.0, 0.0)
        self._prev = (bx, by) if by != 0 else None
        if by == 0:
            return 1  # FIRE: launch the next ball
        target = bx
        if vy > 0:  # falling: where will it meet the paddle?
            lo, hi = p["wall_lo"], p["wall_hi"]
            x = bx + vx * (p["paddle_y"] - by) / vy
            w = hi - lo
            y = (x - lo) % (2 * w)
            target = lo + (y if y <= w else 2 * w - y)
        d = target - (px + p["paddle_offset"])
        return 2 if d > p["deadband"] else 3 if d < -p["deadband"] else 0  # RIGHT, LEFT, NOOP

    def _pong(self, ram: np.ndarray) -> int:
        p = self.params
        d = float(ram[54]) - (float(ram[51]) + p["paddle_offset"])
        return 3 if d > p["deadband"] else 2 if d < -p["deadband"] else 0  # LEFT (down), RIGHT (up), NOOP

    def _qbert(self, ram: np.ndarray) -> int:
        """Jump to the nearest cube still to flip, keeping away from Coily (see :func:`qbert_decode`)."""
        s = qbert_decode(ram)
        colours = set(s["colours"].values())
        first = s["colours"][(0, 0)]
        # all cubes one colour: a round starts (stable) or was just won (colours cycling, the game
        # frozen: a direction sent then would be taken as soon as the next round starts)
        same = getattr(self, "_same", 0)
        self._same = same + 1 if len(colours) == 1 and first == getattr(self, "_last", None) else 0
        self._last = first if len(colours) == 1 else None
        if len(colours) == 1 and self._same < 3:
            return 0
        if self._same >= 3:
            self._start_colour, self._discs_used = first, set()
        if s["disc"] is not None:  # seen riding it (whoever chose the jump): gone for this round
            self._discs_used = getattr(self, "_discs_used", set()) | {s["disc"]}
        if s["cube"] is None:
            return 0  # in the air (or on a disc): inputs are ignored until Q*bert lands
        start_colour = getattr(self, "_start_colour", first)
        todo = {rc for rc, v in s["colours"].items() if v == start_colour}
        best, best_cost = 0, None
        for action, target in qbert_moves(s["cube"]):
            cost = self._qbert_cost(target, todo, s, getattr(self, "_discs_used", set()))
            if cost is not None and (best_cost is None or cost < best_cost):
                best, best_cost = action, cost
        return best

    def _qbert_cost(self, target, todo, s, discs_used) -> float | None:
        """Cost of jumping to ``target``: jumps to the nearest cube to flip, plus large costs for a cube
        Coily is on or can reach in one jump (two: smaller), minus a bonus for catching Sam; a disc
        costs ``disc_cost`` (an escape when every cube is worse) and can be used once a round."""
        p = self.params
        if target in _QBERT_DISCS:
            if target in discs_used:
                return None
            return p["disc_cost"]
        cost = float(_qbert_distance(target, todo)) if todo else 0.0
        for coily in s["coily"]:
            d = _qbert_distance(target, {coily})
            cost += p["enemy_cost"] if d <= 1 else p["near_enemy_cost"] if d == 2 else 0.0
        if target in s["sam"]:
            cost -= p["sam_bonus"]
        return cost


CONTROLLERS: dict[str, RamController] = {
    "breakout": RamController("breakout", epsilon=0.01, params=dict(paddle_offset=9.0, deadband=3.0, paddle_y=182.0,
                                                                   wall_lo=57.0, wall_hi=200.0)),
    "pong": RamController("pong", epsilon=0.02, params=dict(paddle_offset=6.5, deadband=4.0)),
    "qbert": RamController("qbert", epsilon=0.3, params=dict(enemy_cost=1000.0, near_enemy_cost=20.0,
                                                             disc_cost=50.0, sam_bonus=0.5)),
}


def get_controller(task: Task | str, epsilon: float | None = None) -> RamController:
    task = get_task(task) if isinstance(task, str) else task
    if task.name not in CONTROLLERS:
        raise ValueError(f"no behaviour controller for {task.name} yet (controllers: {', '.join(sorted(CONTROLLERS))}); "
                         f"its data cannot be generated here. Use a Minari dataset instead, e.g. "
                         f"--dataset {task.minari_atari_id} where the Minari remote is reachable.")
    c = CONTROLLERS[task.name]
    return c if epsilon is None else RamController(c.game, float(epsilon), dict(c.params))


def run_episode(env, controller: RamController, reset_seed: int, rng: np.random.Generator, record: bool = True):
    """One episode of ``controller`` on the single-frame env ``env``; returns a dict with
    ``frames`` uint8 [T+1, 84, 84], ``actions`` int64 [T], ``rewards``, ``terminations``,
    ``truncations`` (lists) (frames only with ``record``)."""
    obs, _ = env.reset(seed=int(reset_seed))
    controller = RamController(controller.game, controller.epsilon, controller.params)  # fresh state
    n = int(env.action_space.n)
    ale = env.unwrapped.ale
    frames, acts, rews, terms, truncs = [obs] if record else [], [], [], [], []
    while True:
        a = controller.act(ale.getRAM(), rng, n)
        obs, r, te, tr, _ = env.step(a)
        if record:
            frames.append(obs)
        acts.append(a)
        rews.append(float(r))
        terms.append(bool(te))
        truncs.append(bool(tr))
        if te or tr:
            break
    return {"frames": np.stack(frames) if record else None, "actions": np.asarray(acts, dtype=np.int64),
            "rewards": rews, "terminations": terms, "truncations": truncs}


def episode_rng(seed: int, k: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(k)])


def collect_atari_episodes(task: Task | str, transitions: int, seed: int = 0, controller: RamController | None = None,
                           first_episode: int = 0, progress: bool = True, chunk=None):
    """Episodes of the task's controller until at least ``transitions`` steps are stored; calls
    ``chunk(list_of_EpisodeBuffer)`` every ~100K transitions (bounded memory) when given, else
    returns the list of :class:`minari.data_collector.EpisodeBuffer`."""
    from minari.data_collector import EpisodeBuffer
    from tqdm.auto import tqdm

    from ..envs.atari import make_atari_env

    task = get_task(task) if isinstance(task, str) else task
    controller = controller or get_controller(task)
    env = make_atari_env(task, frame_stack=1)
    out, pending, total, k = [], [], 0, first_episode
    bar = tqdm(total=transitions, desc=f"generate {task.name}", unit="step", disable=not progress, smoothing=0.05)
    try:
        while total < transitions:
            ep = run_episode(env, controller, seed * 10**6 + k, episode_rng(seed, k))
            buf = EpisodeBuffer(id=k, seed=seed * 10**6 + k, observations=ep["frames"], actions=ep["actions"],
                                rewards=ep["rewards"], terminations=ep["terminations"],
                                truncations=ep["truncations"], infos={})
            T = len(ep["rewards"])
            bar.update(min(T, transitions - total))
            total += T
            k += 1
            pending.append(buf)
            if chunk is not None and sum(len(b.rewards) for b in pending) >= 100_000:
                chunk(pending)
                pending = []
    finally:
        bar.close()
        env.close()
    if chunk is not None:
        if pending:
            chunk(pending)
        return None
    return pending


def evaluate_controller(task: Task | str, episodes: int = 20, seed: int = 10_000, epsilon: float | None = None):
    """Returns and lengths of ``episodes`` controller episodes (reset seeds ``seed*10**6 + k``)."""
    from ..envs.atari import make_atari_env

    task = get_task(task) if isinstance(task, str) else task
    ctrl = get_controller(task, epsilon)
    env = make_atari_env(task, frame_stack=1)
    rets, lens = [], []
    for k in range(int(episodes)):
        ep = run_episode(env, ctrl, seed * 10**6 + k, episode_rng(seed, k), record=False)
        rets.append(sum(ep["rewards"]))
        lens.append(len(ep["rewards"]))
    env.close()
    return np.asarray(rets), np.asarray(lens)


def controller_card_path(task: Task | str) -> Path:
    task = get_task(task) if isinstance(task, str) else task
    return _POLICIES / f"{task.name}-medium.json"


def write_controller_card(task: Task | str, episodes: int = 20, seed: int = 10_000, out: str | os.PathLike | None = None):
    """Evaluate the controller on ``episodes`` episodes and write its card (atomically)."""
    import platform

    import ale_py

    from ..envs.atari import ATARI_SETTINGS

    task = get_task(task) if isinstance(task, str) else task
    ctrl = get_controller(task)
    t0 = time.time()
    rets, lens = evaluate_controller(task, episodes, seed)
    card = {
        "task": task.name,
        "env_id": task.env_id,
        "kind": "ram-controller",
        "controller": asdict(ctrl),
        "description": "hand-written controller reading the emulator RAM, epsilon-random actions "
                       "(torchrl_lamo/data_making/atari_controllers.py)",
        "env_settings": ATARI_SETTINGS,
        "eval": {"episodes": int(episodes), "reset_seeds": f"{seed * 10**6}..{seed * 10**6 + episodes - 1}",
                 "return_mean": float(rets.mean()), "return_std": float(rets.std()),
                 "return_min": float(rets.min()), "return_max": float(rets.max()),
                 "returns": [float(r) for r in rets], "mean_length": float(lens.mean()),
                 "normalized_score": float(task.normalized_score(rets.mean())), "wall_s": round(time.time() - t0, 1)},
        "medium_band": list(task.medium_band),
        "command": f"python -m torchrl_lamo.datasets controller-card {task.name} --episodes {episodes} --seed {seed}",
        "versions": {"ale_py": ale_py.__version__, "python": platform.python_version()},
    }
    path = Path(out) if out is not None else controller_card_path(task)
    atomic_write_json(path, card)
    return card


def load_controller_card(task: Task | str) -> dict:
    p = controller_card_path(task)
    return json.loads(p.read_text()) if p.exists() else {}


def generate_atari_dataset(task: Task, transitions: int, seed: int, final: Path, dataset_id: str, progress: bool,
                           tmp_root: Path, epsilon: float | None = None):
    """Write the Minari dataset ``dataset_id`` under ``tmp_root`` (the caller moves it into place).

    Frames are stored raw (no JPEG): single grey ``uint8 [84, 84]`` frames, ``T + 1`` per episode;
    actions are the game's minimal-action-set indices. Written in chunks of ~100K transitions."""
    import warnings

    import minari

    from ..envs.atari import ATARI_SETTINGS, make_atari_env
    from .minari_writing import using_minari_root

    ctrl = get_controller(task, epsilon)
    env = make_atari_env(task, frame_stack=1)
    spec, obs_space, act_space = env.spec, env.observation_space, env.action_space
    env.close()
    state = {"ds": None, "returns": [], "lengths": []}
    t0 = time.time()

    def write(buffers):
        state["returns"] += [sum(b.rewards) for b in buffers]
        state["lengths"] += [len(b.rewards) for b in buffers]
        with using_minari_root(tmp_root):
            if state["ds"] is None:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", UserWarning)
                    state["ds"] = minari.create_dataset_from_buffers(
                        dataset_id=dataset_id, buffer=buffers, env=spec, eval_env=spec,
                        observation_space=obs_space, action_space=act_space,
                        algorithm_name=f"RAM controller ({task.name}), epsilon {ctrl.epsilon}",
                        author="torchrl-lamo", author_email="n/a",
                        code_permalink="torchrl_lamo/data_making/atari_controllers.py",
                        ref_min_score=task.ref_min_score, ref_max_score=task.ref_max_score,
                        description=(f"d4rl-atari-style {task.name}-medium data on {task.env_id} (DQN preprocessing, "
                                     "single grey 84x84 frames, stack them at sampling time): a RAM-reading "
                                     f"controller with epsilon={ctrl.epsilon} random actions."),
                        jpeg_encoding=False,
                    )
            else:
                state["ds"].storage.update_episodes(buffers)

    collect_atari_episodes(task, transitions, seed=seed, controller=ctrl, progress=progress, chunk=write)
    rets = np.asarray(state["returns"])
    with using_minari_root(tmp_root):
        state["ds"].storage.update_metadata({"torchrl_lamo": json.dumps({
            "task": task.name, "seed": seed, "reset_seeds": f"{seed * 10**6}..",
            "controller_rng": "numpy.random.default_rng([seed, episode])", "requested_transitions": transitions,
            "policy_card": load_controller_card(task), "controller": asdict(ctrl), "env_settings": ATARI_SETTINGS,
            "frame_layout": "single grey uint8 84x84 frames, T+1 per episode; stack at sampling time",
            "return_mean": float(rets.mean()), "return_std": float(rets.std()),
            "normalized_score": float(task.normalized_score(rets.mean())), "collect_wall_s": round(time.time() - t0, 1),
        })})
    state["ds"] = None
