"""Score table: LaMo vs TorchRL's DT vs the paper's DT vs BC over a (task, ratio, seed)
grid, one budget (an example-script preset) for all, on the same data and evaluator.

A thin caller of ``torchrl_lamo.sweep`` (``docs/sweeps.md``): each run is one cell of a sweep,
a subprocess of an example script into its own folder ``<runs-dir>/<algo>/<task>-r<ratio>-s<seed>``,
run by ``--engine local`` (default), ``ray`` or ``submitit``:

=============  ==========================================================================
lamo           ``examples/offline_lamo.py --preset P``
dt-paper       ``examples/offline_lamo.py --preset P --ablation dt-paper`` (the paper's DT:
               dt-paper backbone, random init, full fine-tuning, linear embeddings, 3 layers)
torchrl-dt     ``examples/offline_dt.py --preset P`` (TorchRL's DecisionTransformer + DTLoss)
bc             ``examples/offline_bc.py --preset P`` (MLP on states)
=============  ==========================================================================

Resumable: a run whose ``results.json`` says ``finished`` is read, not rerun; an
unfinished one is continued with ``--resume``, and a failed one is tried again (``--retries``,
resumed from its checkpoint). Runs go seed-major (every algorithm at seed 0 first), so a grid
cut short by ``--time-budget`` is still balanced. ``--extra`` flags that are session options
(``--device``, ``--threads``, ...) follow a run through ``--resume``; the others only start runs.

Outputs (prefix ``benchmarks/results/scores_<preset>``, or ``scores_<grid name>`` with ``--grid``;
``benchmarks/results/scores`` is the comparison grid's, written with an explicit ``--out-prefix``):
``.json`` (every run and cell), ``.md`` (mean +/- std normalised score per cell beside the paper's
numbers, LaMo minus each method with intervals and tests) and ``.png``.

    python benchmarks/scores.py --preset smoke                          # tiny generated data, ~1-2 min
    python benchmarks/scores.py --preset cpu --tasks hopper,walker2d --seeds 0,1,2 --collect   # tables only
    python benchmarks/scores.py --preset cpu --tasks hopper --ratios 0.01 --seeds 0,1,2
    python benchmarks/scores.py --preset paper --tasks hopper,halfcheetah,walker2d \\
        --ratios 0.005,0.01,0.1,1 --seeds 0,1,2 --extra "--device cuda"    # the GPU grid
    python benchmarks/scores.py --preset cpu --seeds 0,1,2 --engine ray --address auto   # on a Ray cluster
    python benchmarks/scores.py --grid benchmarks/grids/cpu_comparison.yaml --collect \
        --out-prefix benchmarks/results/scores     # a grid file's cells (and records): the committed table

``--grid GRID.yaml`` takes the tasks, ratios, seeds, methods and flags from a sweep's grid file
(its method names must be ones this script labels), records included: the table of a grid run
in pieces on several machines.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

ROOT = C.ROOT
# The paper's column and a label per algorithm; each one's script and flags are in the method table.
_LABELS = {
    "lamo": dict(paper="LaMo", label="LaMo (ours)"),
    "dt-paper": dict(paper="DT", label="DT, paper's (LaMo code path)"),
    "torchrl-dt": dict(paper="DT", label="TorchRL DT"),
    "bc": dict(paper="BC", label="BC"),
    "lamo-no-pretrain": dict(paper=None, label="LaMo w/o pre-training"),
    "lamo-full": dict(paper=None, label="LaMo, full fine-tuning"),
    "lamo-lm0.1": dict(paper="LaMo", label="LaMo, language term 0.1"),
    "lamo-lm0": dict(paper=None, label="LaMo, language term 0"),
    "wiki-rl": dict(paper=None, label="Wiki-RL"),
    "iql": dict(paper="IQL", label="IQL"),
    "cql": dict(paper="CQL", label="CQL"),
    "td3bc": dict(paper=None, label="TD3+BC"),
    "online-lamo": dict(paper=None, label="LaMo, online fine-tuning"),
    "online-lamo-no-pretrain": dict(paper=None, label="LaMo w/o pre-training, online fine-tuning"),
    "online-torchrl-odt": dict(paper=None, label="TorchRL online DT"),
}
DEFAULT_ALGOS = ("lamo", "dt-paper", "torchrl-dt", "bc")  # the committed cpu-preset table
ALGOS = _LABELS
METHOD_TABLE = ROOT / "benchmarks" / "grids" / "methods.yaml"  # name -> script and flags, for every algorithm here

# LAMO_FACTS.md: MuJoCo medium, normalised, mean of 3 seeds: LaMo / DT / CQL / IQL / BC.
PAPER = {
    ("hopper", 0.005): dict(LaMo=57.0, DT=35.8, CQL=37.9, IQL=41.1, BC=47.0),
    ("hopper", 0.01): dict(LaMo=52.0, DT=41.9, CQL=39.8, IQL=51.3, BC=50.0),
    ("hopper", 0.1): dict(LaMo=73.7, DT=57.3, CQL=59.8, IQL=50.6, BC=44.4),
    ("hopper", 1.0): dict(LaMo=74.1, DT=60.9, CQL=61.6, IQL=62.8, BC=47.8),
    ("halfcheetah", 0.005): dict(LaMo=39.0, DT=22.4, CQL=40.5, IQL=34.9, BC=34.8),
    ("halfcheetah", 0.01): dict(LaMo=40.6, DT=29.6, CQL=41.9, IQL=34.8, BC=37.2),
    ("halfcheetah", 0.1): dict(LaMo=42.1, DT=41.7, CQL=45.0, IQL=46.7, BC=42.0),
    ("halfcheetah", 1.0): dict(LaMo=42.5, DT=42.6, CQL=46.7, IQL=48.3, BC=42.2),
    ("walker2d", 0.005): dict(LaMo=66.9, DT=16.7, CQL=51.9, IQL=30.9, BC=24.0),
    ("walker2d", 0.01): dict(LaMo=74.5, DT=38.9, CQL=69.7, IQL=44.5, BC=65.3),
    ("walker2d", 0.1): dict(LaMo=70.4, DT=70.2, CQL=75.2, IQL=69.5, BC=66.7),
    ("walker2d", 1.0): dict(LaMo=73.3, DT=70.2, CQL=81.1, IQL=81.0, BC=57.5),
    # Sparse-reward and Atari (LAMO_FACTS.md and issue 14: LaMo / DT only; Atari normalised by the DQN
    # random/expert). Kitchen's are on D4RL's human data; a score on the scripted local data is not comparable.
    ("reacher2d", 1.0): dict(LaMo=33.0, DT=22.8),
    ("reacher2d", 0.1): dict(LaMo=12.4, DT=2.3),
    ("kitchen-partial", 1.0): dict(LaMo=46.6, DT=33.8),
    ("kitchen-partial", 0.01): dict(LaMo=11.6, DT=0.9),
    ("kitchen-complete", 1.0): dict(LaMo=64.2, DT=52.8),
    ("kitchen-complete", 0.3): dict(LaMo=45.9, DT=31.5),
    ("breakout", 1.0): dict(LaMo=473.4, DT=402.8),
    ("breakout", 0.1): dict(LaMo=136.9, DT=45.0),
    ("qbert", 1.0): dict(LaMo=79.0, DT=28.9),
    ("pong", 1.0): dict(LaMo=125.6, DT=116.1),
}


# --------------------------------------------------------------------------- smoke data
def make_smoke_dataset(root: Path, task: str = "hopper", n_episodes: int = 12, seed: int = 0) -> Path:
    """A tiny real Minari dataset of random-action episodes (seconds), for ``--preset smoke``."""
    import warnings

    import gymnasium as gym
    import numpy as np
    from minari.data_collector import EpisodeBuffer

    from torchrl_lamo.envs import get_task

    t = get_task(task)
    dataset_id = f"torchrl_lamo/{t.name}/medium-v0"
    path = root / dataset_id
    if (path / "data" / "metadata.json").exists():
        return path
    import minari

    from torchrl_lamo.data_making import using_minari_root

    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n_episodes):
        env = gym.make(t.env_id, max_episode_steps=int(rng.integers(10, 60)))
        o, _ = env.reset(seed=seed * 1000 + i)
        obs, act, rew, term, trunc = [o], [], [], [], []
        while True:
            a = (rng.uniform(-1, 1, size=env.action_space.shape) * 0.3).astype(np.float32)
            o, r, te, tr, _ = env.step(a)
            obs.append(o), act.append(a), rew.append(float(r)), term.append(bool(te)), trunc.append(bool(tr))
            if te or tr:
                break
        env.close()
        eps.append(EpisodeBuffer(id=i, seed=seed * 1000 + i, observations=np.stack(obs), actions=np.stack(act),
                                 rewards=rew, terminations=term, truncations=trunc, infos={}))
    with using_minari_root(root):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            minari.create_dataset_from_buffers(
                dataset_id=dataset_id, buffer=eps, env=t.env_id, eval_env=t.env_id, algorithm_name="random-0.3",
                author="benchmarks/scores.py smoke", author_email="n/a", code_permalink="benchmarks/scores.py",
                ref_min_score=t.ref_min_score, ref_max_score=t.ref_max_score)
    return path


# --------------------------------------------------------------------------- runs
def _wait_for_dataset(name: str, wait_s: float) -> None:
    from torchrl_lamo.datasets import DatasetNotFoundError, resolve_dataset

    t_end = time.time() + wait_s
    while True:
        try:
            resolved = resolve_dataset(name, allow_download=False)
            print(f"[scores] dataset {name}: {resolved.path}", flush=True)
            return
        except DatasetNotFoundError as err:
            if time.time() > t_end:
                raise SystemExit(f"[scores] {err}\n(or pass --allow-generate to let each run generate it)") from None
            time.sleep(15)


def split_extra(extra: list[str]) -> tuple[list[str], list[str]]:
    """``--extra`` flags: (run settings, fresh runs only; session flags, every attempt, --resume too)."""
    from torchrl_lamo.trainer.config import SESSION_FIELDS

    run, session, dest = [], [], None
    for tok in extra:
        if tok.startswith("--"):
            name = tok[2:].split("=", 1)[0].replace("-", "_")
            dest = session if name in SESSION_FIELDS or (name.startswith("no_") and name[3:] in SESSION_FIELDS) \
                else run
        (dest if dest is not None else run).append(tok)
    return run, session


_STATUS = {"skipped": "done (cached)", "finished": "done"}


def _run_record(cell: dict) -> dict:
    """A sweep cell as this script's run record (its statuses and fields, as before the sweep package)."""
    rec = {"algo": cell["method"], "task": cell["task"], "ratio": cell["ratio"], "seed": cell["seed"],
           "run_dir": cell["run_dir"], "status": _STATUS.get(cell["status"], cell["status"])}
    if cell.get("command"):
        rec["command"] = cell["command"]
    recs = cell.get("attempt_records") or []
    if recs:
        rec.update(command=recs[-1].get("command"), attempts=len(recs), wall_s=cell["wall_s"], log=cell["log"])
        if cell["status"] == "failed":
            rec["status"] = f"failed ({recs[-1].get('rc')})"
            rec["detail"] = recs[-1].get("detail", "")
    if cell.get("finished"):
        rec.update({k: cell.get(k) for k in ("score", "score_detail", "train_wall_time_s", "train_steps",
                                             "script_wall_time_s", "params", "backbone", "n_evals", "source",
                                             "versions", "hardware", "capped")})
    return rec


# --------------------------------------------------------------------------- tables
def cells(runs: list[dict], paper_ratio: dict | None = None) -> list[dict]:
    """Mean/std per (algo, task, ratio) (the sweep's table), beside the paper's number;
    ``paper_ratio`` maps our ratio to the paper's column (e.g. {0.2: 0.01}: a fifth of a
    50k-transition dataset holds as many transitions as 1% of D4RL's 1M)."""
    from torchrl_lamo.sweep import table_rows

    from torchrl_lamo.sweep.table import finite_score

    paper_ratio = paper_ratio or {}
    out = []
    for row in table_rows(runs, key="algo"):
        pr = float(paper_ratio.get(row["ratio"], row["ratio"]))
        paper = PAPER.get((row["task"], pr), {}).get(ALGOS[row["algo"]]["paper"])
        # episodes the evaluation step cap cut, among those behind the averaged scores
        caps = [r.get("capped") or {} for r in runs if (r["algo"], r["task"], float(r["ratio"])) ==
                (row["algo"], row["task"], row["ratio"]) and finite_score(r) is not None]
        capped = {"episodes": sum(c.get("episodes", 0) for c in caps), "of": sum(c.get("of", 0) for c in caps),
                  "cap": next((c["cap"] for c in caps if c.get("episodes")), None),
                  "inferred": any(c.get("inferred") for c in caps)}
        out.append({**row, "paper_ratio": pr, "paper": paper, "paper_column": ALGOS[row["algo"]]["paper"],
                    "capped": capped})
    return out


BOOTSTRAP = dict(reps=5_000, improvement_reps=2_000, level=0.95, seed=0, gamma=100.0)


def _label(algo: str) -> str:
    return ALGOS[algo]["label"]


def statistics(cells_: list[dict], reference: str = "lamo", *, reps: int = BOOTSTRAP["reps"],
               improvement_reps: int = BOOTSTRAP["improvement_reps"], seed: int = BOOTSTRAP["seed"],
               level: float = BOOTSTRAP["level"], gamma: float = BOOTSTRAP["gamma"]) -> dict:
    """rliable's aggregates (IQM, mean, median, optimality gap) with stratified bootstrap intervals
    per (task, ratio) and over all of them, and ``reference``'s probability of improvement over
    each method in each scope (:mod:`torchrl_lamo.sweep.table`). Only finite scores enter
    (:func:`torchrl_lamo.sweep.table.table_rows` already dropped the others); a method with fewer
    than 2 runs in a scope gets no interval. Over all tasks a method's runs are the seeds it
    holds a finite score for on every task (the matrix is runs x tasks)."""
    from torchrl_lamo.sweep.table import aggregate_intervals, improvement_probability

    groups = sorted({(c["task"], c["ratio"]) for c in cells_})
    by = {(c["task"], c["ratio"], c["algo"]): c for c in cells_ if c["n_seeds"]}
    algos = [a for a in ALGOS if any(k[2] == a for k in by)]
    scopes = [(f"{t} r={r:g}", [(t, r)]) for t, r in groups]
    if len(groups) > 1:
        scopes.append(("all tasks", groups))
    out_scopes, improvement = [], []
    for name, gs in scopes:
        mats, left = {}, {}
        for a in algos:
            if not all((t, r, a) in by for t, r in gs):
                continue
            per = [dict(zip(by[(t, r, a)]["seeds"], by[(t, r, a)]["scores"])) for t, r in gs]
            common = sorted(set.intersection(*(set(p) for p in per)))
            left[a] = sorted(set().union(*(set(p) for p in per)) - set(common))
            if len(common) >= 2:
                mats[a] = [[p[sd] for p in per] for sd in common]
        agg = aggregate_intervals(mats, reps=reps, level=level, seed=seed, gamma=gamma) if mats else {}
        out_scopes.append({"scope": name, "tasks": [list(g) for g in gs], "aggregates": agg,
                           "n_runs": {a: len(m) for a, m in mats.items()},
                           "seeds_left_out": {a: v for a, v in left.items() if v}})
        if reference in mats:
            for a in mats:
                if a != reference:
                    improvement.append({"scope": name, "reference": reference, "other": a,
                                        **improvement_probability(mats[reference], mats[a], reps=improvement_reps,
                                                                  level=level, seed=seed)})
    return {"bootstrap": {"library": "rliable", "method": "percentile, stratified over runs within each task",
                          "reps": reps, "improvement_reps": improvement_reps, "level": level, "seed": seed,
                          "optimality_gap_threshold": gamma},
            "scopes": out_scopes, "improvement": improvement}


def comparisons(cells_: list[dict], reference: str = "lamo", improvement: list[dict] | None = None) -> list[dict]:
    """Per (task, ratio): ``reference`` minus each other algorithm, with an exact paired
    permutation test (:func:`torchrl_lamo.sweep.table.paired_permutation_test`, on the seeds both
    hold), Holm-corrected over the table's whole family of these comparisons, beside the
    probability of improvement of ``improvement`` (from :func:`statistics`), and a plain verdict."""
    from torchrl_lamo.sweep.table import holm, paired_permutation_test

    out = []
    by = {(c["task"], c["ratio"], c["algo"]): c for c in cells_}
    poi = {(i["scope"], i["other"]): i for i in improvement or []}
    for (task, ratio, algo), c in sorted(by.items()):
        ref = by.get((task, ratio, reference))
        if algo == reference or ref is None:
            continue
        a, b = dict(zip(ref["seeds"], ref["scores"])), dict(zip(c["seeds"], c["scores"]))
        rec = {"task": task, "ratio": ratio, "reference": reference, "other": algo, "n_ref": len(a), "n_other": len(b),
               **paired_permutation_test(a, b)}
        if (i := poi.get((f"{task} r={ratio:g}", algo))) is not None:
            rec.update(improvement=i["value"], improvement_low=i["low"], improvement_high=i["high"])
        out.append(rec)
    adjusted = holm([r["p"] for r in out])
    family = sum(p is not None for p in adjusted)
    for rec, q in zip(out, adjusted):
        rec.update(p_holm=q, holm_family=family)
        name, other = _label(reference).replace(" (ours)", ""), _label(rec["other"])
        if q is None:
            rec["verdict"] = f"{name} vs {other}: fewer than 2 paired seeds, no test."
            continue
        d = rec["diff"]
        head = (f"{name} beats {other}" if q < 0.05 and d > 0 else f"{other} beats {name}" if q < 0.05 else
                f"{name} and {other} are not separated")
        pi = (f"; P({name} > {other}) = {rec['improvement']:.2f} [{rec['improvement_low']:.2f}, "
              f"{rec['improvement_high']:.2f}]" if "improvement" in rec else "")
        rec["verdict"] = (f"{head}: mean difference {d:+.1f} over {rec['n_pairs']} paired seeds, exact permutation "
                          f"p = {rec['p']:.3f} (floor {rec['p_min']:.3f}), Holm-adjusted over {family} comparisons "
                          f"p = {q:.3f}{pi}."
                          + (f" Seeds without a pair left out: {', '.join(map(str, rec['unpaired_seeds']))}."
                             if rec["unpaired_seeds"] else ""))
    return out


def run_versions(runs: list[dict]) -> str:
    """The library versions (and CPU model and kernel set, where recorded) the finished runs used:
    one list when they agree, else each differing entry with its values and how many runs had each."""
    seen: dict[str, dict[str, int]] = {}
    for r in runs:
        hw = r.get("hardware") or {}
        cpu = {k: hw[k] for k in ("cpu_model", "cpu_capability") if hw.get(k)}  # kernels change fp32 bits
        for k, v in {**(r.get("versions") or {}), **cpu}.items():
            seen.setdefault(k, {}).setdefault(str(v), 0)
            seen[k][str(v)] += 1
    if not seen:
        return ""
    same = ", ".join(f"{k} {next(iter(v))}" for k, v in seen.items() if len(v) == 1)
    differ = "; ".join(f"{k} " + ", ".join(f"{ver} ({n} runs)" for ver, n in sorted(v.items()))
                       for k, v in seen.items() if len(v) > 1)
    return (f"- runs' versions: {same}" if not differ else
            f"- runs' versions DIFFER (scores may not be comparable): {differ}; the same in all: {same}")


def write_markdown(result: dict, path: Path) -> None:
    m = result["machine"]
    lines = [
        f"# Scores ({result['preset']} preset)",
        "",
        f"- date: {m['date_utc']}; {m['cpu_model']}, {m['cpu_cores']} cores"
        + (f", GPU {m['gpu']}" if m.get("gpu") else ""),
        "- versions: " + ", ".join(f"{k} {v}" for k, v in m["versions"].items()),
        f"- command: `{result['command']}`",
        *([v] if (v := run_versions([r for r in result["runs"] if str(r["status"]).startswith("done")])) else []),
        f"- load average at start {m['loadavg_start']}, at end {result.get('loadavg_end')}",
        *([f"- {result['args']['note']}"] if result.get("args", {}).get("note") else []),
        f"- budget: every algorithm runs its script's `{result['preset']}` preset (same data, sampler, evaluator); "
        "score = the paper's rule (mean D4RL-normalised score over the evaluations in the last 20% of training, "
        "best target return), mean +/- std over seeds (population std).",
        "- paper: LaMo (ICLR 2024) tables, on D4RL's data (MuJoCo medium, Kitchen) or the paper's own (Reacher2d, "
        "Atari), GPT-2, the paper's step counts (MuJoCo/Kitchen 100K); both of our DT rows are compared with the "
        "paper's DT column.",
        "",
        "| task | ratio | algorithm | ours (mean +/- std) | seeds | paper |",
        "|---|---|---|---|---|---|",
    ]
    any_capped = False
    for c in result["cells"]:
        paper = f"{c['paper']:.1f} ({c['paper_column']}" + (
            f", ratio {c['paper_ratio']:g})" if c["paper_ratio"] != c["ratio"] else ")") if c["paper"] is not None else "-"
        cap = c.get("capped") or {}
        mark = ""
        if cap.get("episodes"):
            any_capped = True
            mark = f" (capped: {cap['episodes']} of {cap['of']} episodes cut at {cap['cap']} steps)"
        score = "no finite score" if c["mean"] is None else f"{c['mean']:.1f} +/- {c['std']:.1f}"
        seeds = f"{c['n_seeds']}" + (f" (excluded, no finite score: seed {', '.join(map(str, c['excluded']))})"
                                     if c.get("excluded") else "")
        lines.append(f"| {c['task']} | {c['ratio']:g} | {ALGOS[c['algo']]['label']} | {score}{mark} | "
                     f"{seeds} | {paper} |")
    if any_capped:
        lines += ["", "A score marked capped averages episodes the evaluation's step cap cut before the game ended: "
                  "those returns are of unfinished games, not game scores."
                  + (" (Runs recorded before episodes carried `truncated`: an episode is counted capped when it "
                     "lasted exactly the cap, below the task's own horizon.)"
                     if any((c.get("capped") or {}).get("inferred") for c in result["cells"]) else "")]
    lines += _statistics_markdown(result)
    missing = [r for r in result["runs"] if not str(r["status"]).startswith("done")]
    if missing:
        lines += ["", "Runs without a score:", ""]
        for r in missing:
            lines.append(f"- {r['algo']} {r['task']} r={r['ratio']:g} s={r['seed']}: {r['status']}"
                         + (f" -- {r['detail'].strip().splitlines()[-1][:200]}" if r.get("detail") else ""))
    done = [r for r in result["runs"] if str(r["status"]).startswith("done")]
    if done:
        lines += ["", "Train wall sums every attempt of a run; script wall is its last process only, so a run "
                  "resumed from a checkpoint can show less script wall than train wall.", "",
                  "| run | score | train wall (s) | script wall (s) | steps |", "|---|---|---|---|---|"]
        for r in done:
            lines.append(f"| {r['algo']} {r['task']} r={r['ratio']:g} s={r['seed']} | {r['score']:.1f} | "
                         f"{(r.get('train_wall_time_s') or 0):.0f} | {(r.get('script_wall_time_s') or 0):.0f} | "
                         f"{r.get('train_steps')} |")
    lines.append("")
    from torchrl_lamo.utils import atomic_write_bytes

    atomic_write_bytes(path, "\n".join(lines).encode())


def _ci(d: dict, fmt: str = ".1f") -> str:
    return f"{d['value']:{fmt}} [{d['low']:{fmt}}, {d['high']:{fmt}}]"


def _statistics_markdown(result: dict) -> list[str]:
    st = result.get("statistics") or {}
    comps = result.get("comparisons") or []
    if not st.get("scopes") and not comps:
        return []
    b = st.get("bootstrap") or {}
    prefix = Path(result["out_prefix"]).name
    plots = [p for p in result.get("plots") or [] if p != f"{prefix}.png"]
    lines = ["", "## Aggregates (rliable)", "",
             f"Interquartile mean (IQM), mean, median and optimality gap (below {b.get('optimality_gap_threshold', 100):g}, "
             "the expert's normalised score; lower is better) of the normalised scores, each with its "
             f"{100 * b.get('level', 0.95):g}% stratified bootstrap interval (rliable: runs resampled within each task, "
             f"percentile, {b.get('reps', 0):,} resamples, numpy seed {b.get('seed')}). Per task the matrix is one "
             "column of runs (so rliable's median, the median of the per-task means, is the mean there); over all "
             "tasks a method's runs are the seeds with a finite score on every task. "
             "With a handful of runs a task these intervals are wide and the percentile bootstrap under-covers: "
             "read them with the tests below." + (f" Plots: {', '.join(f'`{p}`' for p in plots)}." if plots else ""), "",
             "| scope | algorithm | runs | IQM | mean | median | optimality gap |", "|---|---|---|---|---|---|---|"]
    for sc in st.get("scopes") or []:
        for algo, agg in sc["aggregates"].items():
            lines.append(f"| {sc['scope']} | {_label(algo)} | {sc['n_runs'][algo]} | {_ci(agg['iqm'])} | "
                         f"{_ci(agg['mean'])} | {_ci(agg['median'])} | {_ci(agg['optimality_gap'])} |")
        if sc.get("seeds_left_out"):
            lines.append(f"| {sc['scope']} | (seeds left out: " + "; ".join(
                f"{_label(a)} {', '.join(map(str, v))}" for a, v in sc["seeds_left_out"].items()) + ") | | | | | |")
    if comps:
        family = comps[0].get("holm_family") or 0
        floor = min((c["p_min"] for c in comps if c.get("p_min") is not None), default=None)
        lines += ["", "## LaMo against each method", "",
                  "P(LaMo > X): rliable's probability of improvement (the chance that a run of LaMo scores above a "
                  "run of X on the task, Mann-Whitney), with its stratified independent bootstrap interval "
                  f"({b.get('improvement_reps', 0):,} resamples, seed {b.get('seed')}). The test: exact two-sided "
                  "paired permutation test of the mean difference on the seeds both hold (`scipy.stats.permutation_test`, "
                  "permutation_type='samples': every sign flip of the per-seed differences), then Holm's correction "
                  f"(statsmodels) over the table's family of {family} comparisons."
                  + (f" With {comps[0]['n_pairs']} paired seeds the smallest possible p is {floor:.3f}, so the smallest "
                     f"possible Holm-adjusted p is {min(1.0, family * floor):.3f}: "
                     + ("no comparison in this table can reach 0.05 after the correction, whatever the scores; "
                        "a separation needs more seeds or a smaller family."
                        if family * floor >= 0.05 else "a separation is possible.")
                     if floor is not None and family else ""), "",
                  "| scope | X | P(LaMo > X) | LaMo - X (mean) | paired seeds | p | p (Holm) |", "|---|---|---|---|---|---|---|"]
        for c in comps:
            pi = (f"{c['improvement']:.2f} [{c['improvement_low']:.2f}, {c['improvement_high']:.2f}]"
                  if "improvement" in c else "-")
            fmt = lambda v, f: "-" if v is None else f"{v:{f}}"  # noqa: E731
            lines.append(f"| {c['task']} r={c['ratio']:g} | {_label(c['other'])} | {pi} | {fmt(c['diff'], '+.1f')} | "
                         f"{c['n_pairs']} | {fmt(c['p'], '.3f')} | {fmt(c['p_holm'], '.3f')} |")
        over = [i for i in st.get("improvement") or [] if i["scope"] == "all tasks"]
        for i in over:
            lines.append(f"| all tasks | {_label(i['other'])} | {_ci(i, '.2f')} | | | | |")
        lines += [""] + [f"- {c['task']} ratio {c['ratio']:g}: {c['verdict']}" for c in comps]
    return lines


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cs = [c for c in result["cells"] if c["n_seeds"]]  # a cell with no finite score has no bar
    groups = sorted({(c["task"], c["ratio"]) for c in cs})
    algos = [a for a in ALGOS if any(c["algo"] == a for c in cs)]
    fig, ax = plt.subplots(figsize=(max(5, 2.2 * len(groups) * max(1, len(algos)) / 2), 4.8))
    width = 0.8 / max(1, len(algos))
    for j, algo in enumerate(algos):
        xs, ys, es, ps = [], [], [], []
        for i, g in enumerate(groups):
            c = next((c for c in cs if c["algo"] == algo and (c["task"], c["ratio"]) == g), None)
            if c is None:
                continue
            xs.append(i + (j - (len(algos) - 1) / 2) * width)
            ys.append(c["mean"]), es.append(c["std"]), ps.append(c["paper"])
        ax.bar(xs, ys, width, yerr=es, capsize=3, label=ALGOS[algo]["label"])
        px = [x for x, p in zip(xs, ps) if p is not None]
        py = [p for p in ps if p is not None]
        ax.scatter(px, py, marker="_", s=400, color="black", zorder=3,
                   label="paper" if j == 0 else None)
    ax.set_xticks(range(len(groups)))
    pr = {(c["task"], c["ratio"]): c.get("paper_ratio", c["ratio"]) for c in cs}
    ax.set_xticklabels([f"{t}\nratio {r:g}" + (f" (paper {pr[(t, r)]:g})" if pr[(t, r)] != r else "")
                        for t, r in groups])
    ax.set_ylabel("normalised score")
    ax.set_title(f"LaMo and baselines, {result['preset']} preset\n(bars: mean +/- std over seeds; black: paper)",
                 fontsize=10)
    ax.axhline(0, color="grey", lw=0.5)
    top = max([c["mean"] + c["std"] for c in cs] + [c["paper"] or 0 for c in cs] + [1.0])
    ax.set_ylim(top=top * 1.1)
    # below the axes: inside, it covered the tallest bars and the paper's marks
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.22), ncol=3, frameon=False)
    fig.tight_layout()
    _save(fig, path)  # the legend sits below the axes
    plt.close(fig)


def _save(fig, path: Path) -> None:
    """``savefig`` to a temporary file beside ``path``, then rename: never a half-written PNG."""
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
    os.replace(tmp, path)


def plot_statistics(result: dict, prefix: Path) -> list[str]:
    """rliable's interval plot of the aggregates (one row of panels per scope) and its
    probability-of-improvement plot (LaMo over each method, per scope): ``<prefix>_aggregates.png``
    and ``<prefix>_improvement.png``; returns the names written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from rliable import plot_utils

    st = result.get("statistics") or {}
    names = {"iqm": "IQM", "mean": "Mean", "median": "Median", "optimality_gap": "Optimality gap"}
    written = []
    scopes = [sc for sc in st.get("scopes") or [] if sc["aggregates"]]
    if scopes:
        path = prefix.with_name(prefix.name + "_aggregates.png")
        parts = []
        for sc in scopes:
            algos = [a for a in ALGOS if a in sc["aggregates"]][::-1]  # rliable draws the first at the bottom
            labels = [_label(a) for a in algos]
            point = {_label(a): np.array([sc["aggregates"][a][k]["value"] for k in names]) for a in algos}
            inter = {_label(a): np.array([[sc["aggregates"][a][k]["low"] for k in names],
                                          [sc["aggregates"][a][k]["high"] for k in names]]) for a in algos}
            fig, _ = plot_utils.plot_interval_estimates(point, inter, metric_names=list(names.values()),
                                                        algorithms=labels, xlabel="normalised score",
                                                        xlabel_y_coordinate=-0.35 if len(algos) < 5 else -0.12)
            fig.suptitle(f"{sc['scope']}: aggregates with {100 * st['bootstrap']['level']:g}% stratified bootstrap "
                         f"intervals (rliable, {st['bootstrap']['reps']:,} resamples, seed {st['bootstrap']['seed']})",
                         y=1 + 0.55 / fig.get_size_inches()[1], fontsize=12)  # above the panel titles
            parts.append(fig)
        # one file: the scopes' figures stacked (each is rliable's own layout)
        import io

        images = []
        for fig in parts:
            buf = io.BytesIO()
            fig.savefig(buf, dpi=100, bbox_inches="tight", format="png")
            plt.close(fig)
            buf.seek(0)
            images.append(plt.imread(buf))
        width = max(im.shape[1] for im in images)
        stacked = np.concatenate([np.pad(im, ((0, 0), (0, width - im.shape[1]), (0, 0)), constant_values=1.0)
                                  for im in images], 0)
        tmp = path.with_name(f".{path.name}.tmp")
        plt.imsave(tmp, stacked, format="png")
        os.replace(tmp, path)
        written.append(path.name)
    imp = st.get("improvement") or []
    if imp:
        path = prefix.with_name(prefix.name + "_improvement.png")
        scope_names = list(dict.fromkeys(i["scope"] for i in imp))
        fig, axes = plt.subplots(1, len(scope_names), figsize=(4.6 * len(scope_names), 0.5 * max(
            sum(i["scope"] == n for i in imp) for n in scope_names) + 1.6), squeeze=False)
        for ax, name in zip(axes[0], scope_names):
            rows = [i for i in imp if i["scope"] == name]
            est = {f"{_label(i['reference']).replace(' (ours)', '')};{_label(i['other'])}": i["value"] for i in rows}
            ci = {f"{_label(i['reference']).replace(' (ours)', '')};{_label(i['other'])}": (i["low"], i["high"])
                  for i in rows}
            plot_utils.plot_probability_of_improvement(est, ci, pair_separator=";", ax=ax, xticks=[0, 0.5, 1],
                                                       ticklabelsize="medium", labelsize="medium")
            ax.axvline(0.5, color="grey", lw=0.8, ls="--")
            ax.set_title(name, fontsize=11, pad=24)  # above rliable's "Algorithm X / Y" column heads
        fig.suptitle(f"probability of improvement P(X > Y), {100 * st['bootstrap']['level']:g}% stratified bootstrap "
                     f"intervals ({st['bootstrap']['improvement_reps']:,} resamples, seed {st['bootstrap']['seed']})",
                     fontsize=10, y=1.06)
        fig.tight_layout()
        _save(fig, path)
        plt.close(fig)
        written.append(path.name)
    return written


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(allow_abbrev=False, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--grid", default=None,
                   help="a sweep GRID.yaml: its cells replace --preset/--tasks/--ratios/--seeds/--algos/--extra")
    p.add_argument("--preset", default="cpu", help="preset of every example script: smoke, cpu or paper")
    p.add_argument("--tasks", default="hopper")
    p.add_argument("--ratios", default="0.01")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--algos", default=",".join(DEFAULT_ALGOS), help=f"comma list of {list(ALGOS)}")
    p.add_argument("--dataset", default=None, help="dataset name/path passed to every run (default: the task's)")
    p.add_argument("--extra", default="", help="extra flags for every run, e.g. '--device cuda'")
    p.add_argument("--runs-dir", default=None, help="where runs go (default runs/scores/<preset>)")
    p.add_argument("--out-prefix", default=None, help="output prefix (default benchmarks/results/scores_<preset>, or scores_<grid name> with --grid)")
    p.add_argument("--timeout", type=float, default=None, help="seconds per run before it is stopped")
    p.add_argument("--time-budget", type=float, default=None, help="start no new run after this many seconds (local)")
    p.add_argument("--paper-ratio", default="",
                   help="compare our ratio with another paper column, e.g. '0.2=0.01' (same number of transitions "
                        "when our dataset has 50k and D4RL's 1M)")
    p.add_argument("--allow-generate", action="store_true",
                   help="let a run generate a missing dataset (off: the shared dataset must exist, so a grid never "
                        "writes a small stand-in over a dataset someone else is generating)")
    p.add_argument("--wait-data", type=float, default=0, help="seconds to wait for a missing dataset")
    p.add_argument("--note", default="", help="a line for the .md header (e.g. the grid file and its budget)")
    p.add_argument("--bootstrap-reps", type=int, default=BOOTSTRAP["reps"],
                   help="resamples of rliable's stratified bootstrap of the aggregates (IQM, mean, median, gap)")
    p.add_argument("--improvement-reps", type=int, default=BOOTSTRAP["improvement_reps"],
                   help="resamples of the probability-of-improvement intervals")
    p.add_argument("--bootstrap-seed", type=int, default=BOOTSTRAP["seed"], help="seed of every bootstrap (recorded)")
    p.add_argument("--dry-run", action="store_true", help="print the commands only; write nothing")
    p.add_argument("--collect", action="store_true",
                   help="start no run: rebuild the .json/.md/.png from the finished runs in --runs-dir")
    p.add_argument("--engine", default="local", choices=["local", "ray", "submitit"],
                   help="who runs the grid (torchrl_lamo.sweep; docs/sweeps.md)")
    p.add_argument("--max-concurrent", type=int, default=None, help="runs at once (local default 1)")
    p.add_argument("--retries", type=int, default=1, help="retries of a failed run (resumed from its checkpoint)")
    p.add_argument("--address", default=None, help="ray: attach to a running Ray head (auto or host:6379)")
    p.add_argument("--num-cpus", type=int, default=None, help="ray: CPUs of a local Ray instance")
    p.add_argument("--debug", action="store_true", help="show the traceback of a usage error")
    args = p.parse_args(argv)
    for flag in ("bootstrap_reps", "improvement_reps"):
        if getattr(args, flag) < 100:
            p.error(f"--{flag.replace('_', '-')} {getattr(args, flag)}: use at least 100 resamples "
                    f"(default {BOOTSTRAP['reps' if flag == 'bootstrap_reps' else 'improvement_reps']})")

    from torchrl_lamo.sweep import Grid, load_grid, run_sweep

    if args.grid:
        grid = load_grid(args.grid, out=args.runs_dir)
        unknown = [m.name for m in grid.methods if m.name not in ALGOS]
        if unknown:
            raise SystemExit(f"--grid {args.grid}: method {unknown[0]!r} has no label here; known: {', '.join(ALGOS)}")
        args.preset, args.runs_dir = grid.preset, str(grid.out)
        args.tasks, args.ratios = ",".join(grid.tasks), ",".join(f"{r:g}" for r in grid.ratios)
        args.seeds, args.algos = ",".join(map(str, grid.seeds)), ",".join(m.name for m in grid.methods)
    algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    for a in algos:
        if a not in ALGOS:
            raise SystemExit(f"unknown algorithm {a!r}; known: {', '.join(ALGOS)}")
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    ratios = [float(r) for r in args.ratios.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    runs_dir = Path(args.runs_dir) if args.runs_dir else ROOT / "runs" / "scores" / args.preset
    # Never the bare ``scores`` prefix by default: that table is the comparison grid's, and a quick
    # preset run must not overwrite it.
    prefix = Path(args.out_prefix) if args.out_prefix else (
        C.RESULTS / (f"scores_{grid.name}" if args.grid else f"scores_{args.preset}"))
    extra = shlex.split(args.extra)
    paper_ratio = {float(a): float(b) for a, b in (kv.split("=") for kv in args.paper_ratio.split(",") if kv)}

    import torch

    device = torch.device("cuda" if "cuda" in args.extra and torch.cuda.is_available() else "cpu")
    result = {"benchmark": "scores", "command": C.command_line(), "args": vars(args), "preset": args.preset,
              "machine": C.machine_info(device), "out_prefix": str(prefix), "runs": []}
    t_start = time.perf_counter()
    datasets = {}
    for task in ([] if args.grid else tasks):
        if args.dataset:
            datasets[task] = args.dataset
        elif args.preset == "smoke" and not args.dry_run:
            datasets[task] = str(make_smoke_dataset(runs_dir / "data", task))
        elif args.preset != "smoke" and not args.allow_generate:
            if "--generate-transitions" not in extra:  # once, however many tasks
                extra = [*extra, "--generate-transitions", "0"]
            if not (args.dry_run or args.collect):
                _wait_for_dataset(f"{task}-medium", args.wait_data)
    run_args, session_args = split_extra(extra)
    grid = grid if args.grid else Grid.from_dict(dict(
        name=f"scores-{args.preset}", root=str(ROOT), out=str(runs_dir), preset=args.preset, tasks=tasks,
        ratios=ratios, seeds=seeds, methods=algos, method_table=str(METHOD_TABLE),
        args=run_args, session_args=session_args, datasets=datasets, retries=args.retries, timeout_s=args.timeout,
        env={"HF_HUB_OFFLINE": "1"}), source="benchmarks/scores.py")
    kw = dict(max_concurrent=args.max_concurrent or (1 if args.engine == "local" else None))
    if args.engine == "local":
        kw["time_budget_s"] = args.time_budget
    elif args.time_budget is not None:
        raise SystemExit("--time-budget is for --engine local")
    if args.engine == "ray":
        kw.update(address=args.address, num_cpus=args.num_cpus)
    sweep = run_sweep(grid, engine=args.engine, dry_run=args.dry_run, collect_only=args.collect,
                      command=result["command"], **kw)
    result["runs"] = [_run_record(c) for c in sweep["cells"]]
    result["sweep"] = {k: sweep.get(k) for k in ("sweep_id", "engine", "wall_s", "counts")}
    result["cells"] = cells(result["runs"], paper_ratio)
    if args.dry_run:  # commands only (the sweep printed them): the committed results stay as they are
        result["comparisons"] = comparisons(result["cells"])
        return result
    result["statistics"] = statistics(result["cells"], reps=args.bootstrap_reps,
                                      improvement_reps=args.improvement_reps, seed=args.bootstrap_seed)
    result["comparisons"] = comparisons(result["cells"], improvement=result["statistics"]["improvement"])
    result["loadavg_end"] = list(os.getloadavg())
    result["wall_s"] = time.perf_counter() - t_start
    pngs = []
    prefix.parent.mkdir(parents=True, exist_ok=True)
    if any(c["n_seeds"] for c in result["cells"]):
        plot(result, prefix.with_suffix(".png"))
        pngs.append(prefix.with_suffix(".png").name)
        pngs += plot_statistics(result, prefix)
    result["plots"] = pngs
    C.write_json(prefix.with_suffix(".json"), result)
    write_markdown(result, prefix.with_suffix(".md"))
    print(f"[scores] wrote {prefix.with_suffix('.json')}, .md" + "".join(f", {p}" for p in pngs))
    for c in result["cells"]:
        score = "no finite score" if c["mean"] is None else f"{c['mean']:.1f} +/- {c['std']:.1f}"
        print(f"  {c['algo']:11s} {c['task']} r={c['ratio']:g}: {score} (n={c['n_seeds']}; paper {c['paper']})")
    return result


if __name__ == "__main__":
    from torchrl_lamo.trainer.config import cli

    cli(main)  # a usage error (a bad grid, a sweep running on its folders) is one line and exit 2
