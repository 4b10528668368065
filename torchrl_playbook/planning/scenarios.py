"""Sub-task chain scenarios on ``PlayTable-v1`` (sec. 6.2 of the paper, our version of CALVIN's chains).

A scenario is an initial state and k hidden sub-tasks. Its goal observation is what the scripted expert
(:class:`~torchrl_playbook.data.experts.PlayTableExpert`) reaches by doing those sub-tasks, in an order the
table allows (``push_a`` before ``stack_c``), from that exact initial state. The agent sees only its own
observation and the goal observation; an episode ends when every goal sub-task holds or when the budget of
``budget_per_subtask * k`` steps is spent.

Scenario ``j`` of chain length ``k`` is drawn from ManiSkill seed ``SCENARIO_SEED_BASE + 10**6 k + j`` (far from
the data's seeds, which start at 0): its sub-tasks, their order and the initial state all follow from the seed,
so the same seed gives the same scenario (tested). A seed whose expert run fails to reach its goal is skipped
(counted in ``ScenarioSet.skipped``). Every scenario runs in a freshly built scene (ManiSkill's
``reconfiguration_freq=1``), so nothing carries from one scenario into the next.

Metrics (:func:`chain_metrics`), the layout of the paper's Table 2: the share of scenarios with at least i of
their k goal sub-tasks holding at the end (i = 1..k) and the average length (the mean number holding). The agent
is told no order, so sub-tasks are counted in any order, not as prefixes of the expert's.
"""
from __future__ import annotations

import io
import logging
import multiprocessing as mp
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
import torch
from torchrl.data import Unbounded
from torchrl.envs import Transform
from torchrl.envs.utils import step_mdp

from torchrl_playbook.io import atomic_save, read_json, write_json
from torchrl_playbook.progress import Progress
from torchrl_playbook.training.trainer import rng_state, set_rng_state

logger = logging.getLogger(__name__)

TASK = "PlayTable-v1"
SCENARIO_SEED_BASE = 2 * 10**9
"""scenario seeds start here: above the data's (from 0) and the evaluation episodes' (from 10**9)"""


@dataclass
class Scenario:
    seed: int
    subtasks: list[str]
    """the goal's sub-tasks, in the order the expert did them"""
    initial_state: dict
    """ManiSkill ``get_state_dict()`` at the start"""
    goal: torch.Tensor
    """[D] the goal observation"""
    expert_steps: int


@dataclass
class ScenarioSet:
    k: int
    scenarios: list[Scenario]
    skipped: list[int] = field(default_factory=list)
    """seeds whose expert run missed its goal"""


def _order(subtasks: list[str]) -> list[str]:
    from torchrl_playbook.envs.play_table import ORDER

    out = list(subtasks)
    for first, then in ORDER:
        if first in out and then in out and out.index(first) > out.index(then):
            i, j = out.index(then), out.index(first)
            out[i], out[j] = out[j], out[i]
    return out


def scenario_env(obs_pad_to: Optional[int] = None, render_size: int = 64):
    """The ``PlayTable-v1`` env scenarios run in (a fresh scene at every reset)."""
    from torchrl_playbook.envs import ManiSkillEnv

    return ManiSkillEnv(TASK, obs_pad_to=obs_pad_to, render_size=render_size, reconfiguration_freq=1,
                        max_episode_steps=10**6)


def make_scenario(env, seed: int, k: int) -> Optional[Scenario]:
    """Scenario of ``seed`` with ``k`` sub-tasks, or None when the expert misses its goal from that state."""
    from torchrl_playbook.data.experts import PlayTableExpert
    from torchrl_playbook.envs.play_table import SUBTASKS

    rng = np.random.default_rng(seed)
    subtasks = _order([SUBTASKS[i] for i in rng.permutation(len(SUBTASKS))[:k]])
    env.set_seed(seed)
    td = env.reset()
    u = env.unwrapped
    initial = _clone(u.get_state_dict())
    expert = PlayTableExpert(u, rng, plan=subtasks)
    steps = 0
    while not expert.finished() and steps < 150 * k:
        td["action"] = torch.from_numpy(expert.act())[None]
        td = step_mdp(env.step(td))
        steps += 1
    held = u.conditions()[0]
    if not all(bool(held[SUBTASKS.index(s)]) for s in subtasks):
        return None
    return Scenario(seed, subtasks, initial, td["observation"][0].clone(), steps)


def _clone(state):
    if isinstance(state, dict):
        return {k: _clone(v) for k, v in state.items()}
    return state.clone() if torch.is_tensor(state) else state


def make_scenarios(k: int, n: int, env=None, path: Optional[Path] = None, progress: bool = True) -> ScenarioSet:
    """``n`` scenarios of ``k`` sub-tasks (cached in ``path``, a ``.pt`` file, when given)."""
    if path is not None and Path(path).exists():
        saved = torch.load(path, weights_only=True)
        if saved["k"] == k and len(saved["scenarios"]) >= n:
            return ScenarioSet(k, [Scenario(**s) for s in saved["scenarios"][:n]], saved["skipped"])
    own = env is None
    env = env or scenario_env()
    out, skipped = [], []
    bar = Progress(n, f"scenarios k={k}", unit="scenario", enabled=progress)
    j = 0
    try:
        while len(out) < n:
            seed = SCENARIO_SEED_BASE + 10**6 * k + j
            j += 1
            s = make_scenario(env, seed, k)
            if s is None:
                skipped.append(seed)
                continue
            out.append(s)
            bar.update(1)
    finally:
        bar.close()
        if own:
            env.close()
    if path is not None:
        atomic_save(dict(k=k, skipped=skipped, scenarios=[s.__dict__ for s in out]), path)
    return ScenarioSet(k, out, skipped)


def run_scenario(policy: Callable, env, scenario: Scenario, budget_per_subtask: int) -> dict:
    """Run ``policy`` (a TensorDict module reading ``observation`` and ``goal``) on ``scenario``; returns which goal
    sub-tasks hold at the end, the steps used, whether the whole goal was reached and, for a playbook policy, the
    play it acted with at each step (``plays``)."""
    from torchrl_playbook.envs.play_table import SUBTASKS, goal_mask
    from torchrl_playbook.modules.policy import PLAY_INDEX

    env.set_seed(scenario.seed)
    td = env.reset()
    u = env.unwrapped
    u.set_state_dict(scenario.initial_state)
    u.goal_mask[:] = goal_mask(scenario.subtasks).to(u.goal_mask.device)
    td["observation"] = env._obs(u.get_obs())
    goal = env._obs(scenario.goal[None])  # padded as the env's observations are
    td["goal"] = goal
    budget = budget_per_subtask * len(scenario.subtasks)
    steps, reached, plays = 0, False, []
    with torch.no_grad():
        while steps < budget:
            td = policy(td)
            if PLAY_INDEX in td.keys():  # a playbook policy: the play it acts with at this step
                plays.append(int(td.get(PLAY_INDEX).reshape(-1)[0]))
            td = env.step(td)
            steps += 1
            if bool(td["next", "success"].all()):
                reached = True
                break
            td = step_mdp(td)
            td["goal"] = goal
    held = u.conditions()[0]
    done = {s: bool(held[SUBTASKS.index(s)]) for s in scenario.subtasks}
    out = dict(seed=scenario.seed, subtasks=scenario.subtasks, done=done, steps=steps, reached=reached)
    if plays:
        out["plays"] = plays
    return out


def chain_metrics(results: list[dict], k: int) -> dict:
    """Share of scenarios with >= i goal sub-tasks done (``at_least_{i}``, i = 1..k) and ``avg_length``."""
    counts = np.array([sum(r["done"].values()) for r in results])
    out = {f"at_least_{i}": float((counts >= i).mean()) for i in range(1, k + 1)}
    out["avg_length"] = float(counts.mean())
    out["scenarios"] = len(results)
    return out


def subtask_success(summary: dict) -> dict[str, tuple[float, int]]:
    """Per goal sub-task of a summary's scenarios: (share of the scenarios asking for it where it is done, their
    number); Table 3's cells on the 1-chains."""
    by: dict[str, list[bool]] = {}
    for r in summary["results"]:
        for s, done in r["done"].items():
            by.setdefault(s, []).append(bool(done))
    return {s: (float(np.mean(v)), len(v)) for s, v in by.items()}


def evaluation_seed(seed: int, name: str, k: int) -> int:
    """The generator seed of selector ``name``'s evaluation on chains of ``k`` in a run of training seed ``seed``
    (stable across processes, unlike ``hash``)."""
    return zlib.crc32(f"{seed}/{name}/{k}".encode())


_WORKER: dict = {}
"""an evaluation worker's env, policy and scenarios (:func:`_worker_init`)"""


def _worker_init(payload: bytes, obs_pad_to: Optional[int], threads: int) -> None:
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    torch.set_num_threads(threads)
    # the policy and scenarios come as torch.save bytes: a copy of their own, where tensors pickled directly would
    # be moved into shared memory and hold a file descriptor each in this and the parent process
    loaded = torch.load(io.BytesIO(payload), weights_only=False)
    env = scenario_env(obs_pad_to)
    _WORKER.update(env=env, policy=loaded["make_policy"](env), scenarios=loaded["scenarios"])


def _scenario_seed(seed: int, scenario: Scenario) -> int:
    return zlib.crc32(f"{seed}/{scenario.seed}".encode())


def _worker_run(job: tuple) -> tuple[dict, torch.Tensor]:
    index, budget_per_subtask, seed = job
    scenario = _WORKER["scenarios"][index]
    torch.manual_seed(_scenario_seed(seed, scenario))
    outcome = run_scenario(_WORKER["policy"], _WORKER["env"], scenario, budget_per_subtask)
    return outcome, torch.get_rng_state()


def _run_in_workers(make_policy: Callable, todo: list, budget_per_subtask: int, obs_pad_to: Optional[int],
                    seed: int, workers: int, threads: int):
    """Yield the outcomes of ``todo``'s scenarios in order, run by ``workers`` spawned processes (SAPIEN's renderer
    is not fork-safe) of ``threads`` torch threads each, every one with its own env and ``make_policy(env)``; after
    each, this process's torch generator is set to the state the scenario left, as one process would hold it.

    An executor rather than ``multiprocessing.Pool``: a worker that fails to start (its env, its policy) breaks it
    with an error, where a pool would start replacements that fail the same way, forever."""
    from concurrent.futures import ProcessPoolExecutor

    buffer = io.BytesIO()
    torch.save(dict(make_policy=make_policy, scenarios=todo), buffer)
    jobs = [(i, budget_per_subtask, seed) for i in range(len(todo))]
    executor = ProcessPoolExecutor(min(workers, len(todo)), mp_context=mp.get_context("spawn"),
                                   initializer=_worker_init, initargs=(buffer.getvalue(), obs_pad_to, threads))
    try:
        for outcome, rng in executor.map(_worker_run, jobs):
            torch.set_rng_state(rng)
            yield outcome
    finally:
        executor.shutdown(wait=True, cancel_futures=True)


def evaluate_scenarios(make_policy: Callable, scenarios: ScenarioSet, budget_per_subtask: int,
                       out: Optional[Path] = None, obs_pad_to: Optional[int] = None, progress: bool = True,
                       name: str = "", seed: Optional[int] = None, workers: int = 1,
                       threads: Optional[int] = None) -> dict:
    """Run ``make_policy(env)`` on every scenario (one episode each); the summary (:func:`chain_metrics` plus every
    scenario's outcome) is cached as ``out`` (JSON).

    An ``out`` of the same scenarios is read back; one of more scenarios gives the summary of the first ones asked
    for; one of fewer (the first of those asked for) is extended with the rest. Any other ``out`` (other scenarios,
    another budget) is an error naming it. With ``out``, each finished scenario is also kept in ``OUT.partial.pt``
    with every RNG's state after it, so a killed evaluation started again skips the scenarios it finished (a
    partial file of more scenarios than asked for is read for the first ones and kept); each scenario runs in a
    freshly built scene. With ``seed`` (:func:`evaluation_seed`), torch's generator is seeded before every
    scenario from ``seed`` and the scenario's own seed, so a sampling selector's draws on a scenario depend neither
    on what ran before it in the process nor on how many scenarios come before it: a resumed or extended
    evaluation draws what an uninterrupted one would (torch's draws: numpy's and Python's generators are not
    seeded; no selector uses them). Without it the draws go on from the generator's state (restored from the
    partial file on a resume).

    ``workers`` > 1 (which needs ``seed``) runs the scenarios in that many spawned processes, each with its own
    env and ``make_policy(env)`` from a pickled copy (:class:`~torchrl_playbook.pipeline.SelectorPolicy` is such a
    ``make_policy``), at ``threads`` torch threads each (default: this process's count; on few cores pass 1).
    Outcomes are kept in scenario order, and they, the partial file and torch's generator afterwards equal a
    one-process evaluation's at that thread count (tested): a scenario's draws depend only on the seeds, and its
    scene is built afresh. Not carried into the workers: a planner's own ``generator`` (each worker's copy goes on
    from the same state), exploration types and other process-wide settings of this process. Spawned workers
    import the calling script again, so a script calling this with workers needs ``if __name__ == "__main__":``."""
    seeds = [s.seed for s in scenarios.scenarios]
    results = []
    if out is not None and Path(out).exists():
        saved = read_json(out, "delete it to evaluate again")
        done = [r["seed"] for r in saved["results"]]
        n = min(len(done), len(seeds))
        if saved.get("k") != scenarios.k or saved.get("budget_per_subtask") != budget_per_subtask or \
                done[:n] != seeds[:n]:
            raise ValueError(f"{out}: an evaluation of other scenarios or another budget; delete it to evaluate "
                             "these")
        results = saved["results"][:n]
    from_json, keep_partial = len(results), False
    partial = None if out is None else Path(str(out) + ".partial.pt")
    if len(results) < len(seeds) and partial is not None and partial.exists():
        saved = torch.load(partial, weights_only=True)
        m = min(len(saved["seeds"]), len(seeds))
        if saved["k"] != scenarios.k or saved["budget_per_subtask"] != budget_per_subtask or \
                saved["seeds"][:m] != seeds[:m]:
            raise ValueError(f"{partial}: a partial evaluation of other scenarios or another budget; delete it to "
                             "evaluate from the first scenario")
        if len(saved["results"]) > len(seeds):  # a longer evaluation under way: read its first ones, keep it
            results, keep_partial = saved["results"][: len(seeds)], True
        elif len(saved["results"]) > len(results):
            results = saved["results"]
            set_rng_state(saved["rng"])
            logger.info("%s: resuming after %d of %d scenarios", partial, len(results), len(seeds))
    if 0 < from_json == len(results) < len(seeds):
        logger.info("%s: extending %d to %d scenarios", out, from_json, len(seeds))
    if workers < 1:
        raise ValueError(f"evaluate_scenarios: workers must be >= 1, got {workers}")
    if workers > 1 and seed is None:
        raise ValueError("evaluate_scenarios: workers > 1 needs an evaluation seed (a scenario's draws must not "
                         "depend on which process runs it)")
    if len(results) < len(seeds):
        todo = scenarios.scenarios[len(results):]
        bar = Progress(len(seeds), f"{name or 'policy'} k={scenarios.k}", initial=len(results), unit="scenario",
                       enabled=progress)
        env = outcomes = None
        try:
            if workers > 1:
                threads = threads or torch.get_num_threads()
                if workers * threads > (os.cpu_count() or 1):
                    logger.warning("%d evaluation workers x %d threads on %d cores: pass threads=1 (--threads 1)",
                                   workers, threads, os.cpu_count())
                # workers even for one scenario left: it runs at the workers' threads, as the ones before it did
                outcomes = _run_in_workers(make_policy, todo, budget_per_subtask, obs_pad_to, seed, workers, threads)
            else:
                env = scenario_env(obs_pad_to)
                policy = make_policy(env)

                def serial():
                    for s in todo:
                        if seed is not None:
                            torch.manual_seed(_scenario_seed(seed, s))
                        yield run_scenario(policy, env, s, budget_per_subtask)

                outcomes = serial()
            for outcome in outcomes:
                results.append(outcome)
                bar.update(1)
                if partial is not None:
                    atomic_save(dict(k=scenarios.k, budget_per_subtask=budget_per_subtask,
                                     seeds=seeds[: len(results)], results=results, rng=rng_state()), partial)
            bar.close()
        finally:
            if outcomes is not None:
                outcomes.close()  # ends the workers now, not when the generator is collected
            if env is not None:
                env.close()
    summary = dict(chain_metrics(results, scenarios.k), k=scenarios.k, budget_per_subtask=budget_per_subtask,
                   results=results)
    if out is not None and len(results) > from_json and not keep_partial:
        write_json(summary, out)
        partial.unlink(missing_ok=True)
    return summary


def chain_table(summaries: dict[str, list[dict]], k: int) -> str:
    """The layout of the paper's Table 2 for chains of ``k``: rows "i of k done" and the average length, one
    column per method; a cell is the mean ± std over the method's summaries (one per training seed)."""
    methods = list(summaries)
    lines = [f"| k = {k} | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    rows = [(f"≥ {i} of {k} done", f"at_least_{i}") for i in range(1, k + 1)] + [("average length", "avg_length")]
    for label, key in rows:
        cells = []
        for m in methods:
            v = [s[key] for s in summaries[m]]
            cells.append(mean_std(v, 3, "-"))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    n = sorted({s["scenarios"] for m in methods for s in summaries[m]})
    seeds = {m: len(summaries[m]) for m in methods}
    if len(set(seeds.values())) == 1:
        per = f"{next(iter(seeds.values()))} training seed(s)"
    else:
        per = "training seeds: " + ", ".join(f"{m} {c}" for m, c in seeds.items())
    lines.append(f"\n{'/'.join(map(str, n))} scenarios per seed, {per}")
    return "\n".join(lines)


def mean_std(values: Optional[Sequence[float]], digits: int = 2, missing: str = "—") -> str:
    """A table cell: "mean ± std" over several values (population std, as every table here), the value alone
    for one, ``missing`` for none (or None)."""
    if values is None or len(values) == 0:
        return missing
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}"


def continual_chain_table(steps: Sequence[str], runs: Sequence[dict], joint: Sequence[dict] = ()) -> str:
    """The layout of the paper's Table 3 on PlayTable-v1: a row per (step, planning sets), columns the goal
    sub-tasks of the 1-chains (success per sub-task) and the longer chains' average length; a cell is the mean ±
    std over the runs; a sub-task in no step's data so far in italics.

    Args:
        steps: each step's sub-tasks, comma-separated (``"push_a,pull_b,stack_c"``), the base first.
        runs: per training run, ``{(step, planner, k): summary}`` (planner ``mcts``: over every planning set so
            far; ``mcts_newest``: the newest set alone).
        joint: per run of the joint reference (one playbook on every step's data), ``{k: summary}``.
    """
    from torchrl_playbook.envs.play_table import SUBTASKS

    cells: dict[tuple, list[float]] = {}

    def add(row, k, summary):
        if k == 1:
            for sub, (share, _) in subtask_success(summary).items():
                cells.setdefault((*row, sub), []).append(share)
        else:
            cells.setdefault((*row, f"k{k}"), []).append(summary["avg_length"])

    ks = sorted({k for run in runs for (_, _, k) in run})
    for run in runs:
        for (step, name, k), summary in run.items():
            add((step, name), k, summary)
    for run in joint:
        for k in ks:
            if k in run:
                add(("joint", "mcts"), k, run[k])
    longer = [k for k in ks if k > 1]
    cols = (list(SUBTASKS) if 1 in ks else []) + [f"k{k}" for k in longer]
    head = ["after", "planning sets"] + (list(SUBTASKS) if 1 in ks else []) + [f"k = {k} avg length" for k in longer]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    news, learned_by = [], []  # per step: the sub-tasks it adds, and every one learned by then
    for step in steps:
        known = set().union(*learned_by) if learned_by else set()
        news.append([t for t in (s.strip() for s in step.split(",")) if t and t not in known])
        learned_by.append(known | set(news[-1]))
    keys = sorted({(step, name) for step, name, _ in cells if step != "joint"})
    keys += [("joint", "mcts")] if any(c[0] == "joint" for c in cells) else []
    for step, name in keys:
        if step == "joint":
            row, learned = ["joint (all data at once)", "one"], set(SUBTASKS)
        else:
            row = ["init" if step == 0 else f"step {step} (+{', '.join(news[step])})",
                   "all so far" if name == "mcts" else "the newest alone"]
            learned = learned_by[step]
        for c in cols:
            v = cells.get((step, name, c))
            text = mean_std(v)
            row.append(f"*{text}*" if c in SUBTASKS and c not in learned else text)
        lines.append("| " + " | ".join(row) + " |")
    n = sorted({s["scenarios"] for run in runs for s in run.values() if "scenarios" in s})
    per = f"{'/'.join(map(str, n))} scenarios per chain length; " if n else ""
    over = (f"mean ± std over runs (extension {len(runs)}, joint {len(joint)}); " if len(runs) > 1 or len(joint) > 1
            else "")
    return "\n".join(lines) + (f"\n\nsuccess on the 1-chains per goal sub-task, average length of the longer chains; "
                               f"{per}{over}italics: a sub-task in no step's data so far")


class SetGoal(Transform):
    """A TorchRL transform that puts a fixed ``goal`` observation beside every ``observation`` (at reset and after
    every step), so that goal-conditioned policies and planners run in any TorchRL env and collector."""

    def __init__(self, goal: torch.Tensor):
        super().__init__(in_keys=[], out_keys=["goal"])
        self.register_buffer("goal", goal.float())

    def _with_goal(self, td):
        td.set("goal", self.goal.expand(*td.batch_size, self.goal.shape[-1]).to(td.device))
        return td

    def _call(self, tensordict):
        return self._with_goal(tensordict)

    def _reset(self, tensordict, tensordict_reset):
        return self._with_goal(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        shape = (*observation_spec.shape, self.goal.shape[-1])
        observation_spec["goal"] = Unbounded(shape=shape, dtype=torch.float32, device=observation_spec.device)
        return observation_spec
