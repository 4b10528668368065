"""How well a trained CQL or IQL critic fits its own training data, from a Table-18 run folder's checkpoint.

    python benchmarks/critic_check.py results/shipped_16k/runs/cql__PushCube-v1__0

Prints, over the task's transitions: Q on the data's actions (the smaller of the two critics, as the TD target
uses), the data's discounted returns, Q on uniform random actions and on the actor's own actions, the actor's
mean squared distance from the data's actions, the TD target's mean excess over Q on the data, Q at the episodes'
last steps against the others, and how far the value each TD target bootstraps from lies below the target critics'
Q at the data's own next action (:func:`next_action_deficit`). No episode is
run: this reads training data only, so it can choose a training setting without looking at evaluation episodes.

The returns are the discounted rewards to the episode's end plus a tail ``r_T * gamma / (1 - gamma)`` (the last
reward held for ever): the demonstrations stop at success and, with ``success_ends`` off, the TD targets
bootstrap past it, so the return-to-go of the episode alone would understate what Q estimates.
"""
from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.distributions.utils import rsample_and_log_prob

from torchrl_playbook.baselines import action_spec, make_baseline, recorded_config
from torchrl_playbook.config import DataConfig, cli
from torchrl_playbook.pipeline import Run, load_data
from torchrl_playbook.training import load_checkpoint


@dataclass
class CriticCheckConfig:
    """Which run to read."""

    run_dir: tyro.conf.Positional[Path] = tyro.MISSING
    """a baseline's run folder, ``OUT/runs/{cql,iql}__TASK__SEED``"""
    data_dir: str = "datasets"
    """folder of the task's demonstrations (TASK.h5), for a run whose record names no file"""
    max_steps: int = 20_000
    """transitions read: the first whole episodes, in storage order, up to this many steps"""


def discounted_returns(reward: torch.Tensor, episode: torch.Tensor, gamma: float) -> torch.Tensor:
    """Per step, the discounted reward to its episode's end plus the last reward held for ever after it.
    ``reward`` and ``episode`` are [T], episodes contiguous in order."""
    out = torch.empty_like(reward)
    nxt = 0.0
    for t in range(len(reward) - 1, -1, -1):
        if t == len(reward) - 1 or episode[t + 1] != episode[t]:
            nxt = float(reward[t]) / (1 - gamma)  # the value after the episode's last step: its reward for ever
        nxt = float(reward[t]) + gamma * nxt
        out[t] = nxt
    return out


def q_min(loss, observation: torch.Tensor, action: torch.Tensor, target: bool = False) -> torch.Tensor:
    """The smaller of the loss's Q networks at (observation, action); ``target``: of its target networks."""
    params = loss.target_qvalue_network_params if target else loss.qvalue_network_params
    values = []
    for i in range(params.shape[0]):
        with params[i].to_module(loss.qvalue_network):
            td = loss.qvalue_network(TensorDict(observation=observation, action=action, batch_size=action.shape[:1]))
        values.append(td["state_action_value"].squeeze(-1))
    return torch.stack(values).min(0).values


def bootstrap_value(baseline, observation: torch.Tensor) -> torch.Tensor:
    """The value the TD target reads at next states [T, D], as the loss forms it: IQL's V(s') (``IQLLoss`` keeps no
    target value net); CQL's min Q_target(s', a') at one action a' drawn from the actor, less alpha log pi(a'|s')
    unless the backup is deterministic (``CQLLoss._get_value_v``)."""
    loss, td = baseline.loss, TensorDict(observation=observation, batch_size=observation.shape[:1])
    if baseline.method == "iql":
        with loss.value_network_params.to_module(loss.value_network):
            return loss.value_network(td)["state_value"].squeeze(-1)
    with set_exploration_type(ExplorationType.RANDOM):
        action, log_prob = rsample_and_log_prob(baseline.actor.get_dist(td))
    value = q_min(loss, observation, action, target=True)
    return value if loss.deterministic_backup else value - loss._alpha * log_prob


def td_target(baseline, batch) -> torch.Tensor:
    """The TD target of each transition as the loss forms it: r + gamma :func:`bootstrap_value` (s')."""
    nxt = batch["next"]
    going_on = (~nxt["terminated"].reshape(-1)).float()
    return nxt["reward"].reshape(-1).float() + baseline.cfg.gamma * going_on * bootstrap_value(baseline,
                                                                                           nxt["observation"])


def next_action_deficit(baseline, batch, episode: torch.Tensor) -> torch.Tensor:
    """Per transition whose episode goes on in the data: min Q_target(s', a'_data) - the bootstrap value at s',
    a'_data the action the data took at s' (the next row). > 0 on average: the TD targets read less than the target
    critics give the data's own next step. ``batch`` rows [T] in storage order, ``episode`` [T] their episodes."""
    same = episode[1:] == episode[:-1]
    nxt = batch["next", "observation"][:-1][same]
    return q_min(baseline.loss, nxt, batch["action"][1:][same], target=True) - bootstrap_value(baseline, nxt)


def main(argv=None) -> None:
    cfg = cli(CriticCheckConfig, argv=argv, description=__doc__.split("\n\n")[0])
    method, task, _ = cfg.run_dir.name.split("__")
    if method not in ("cql", "iql"):
        raise SystemExit(f"{cfg.run_dir}: a {method!r} run has no critic (cql or iql runs only)")
    if not (cfg.run_dir / "config.json").exists():
        raise SystemExit(f"{cfg.run_dir}: no config.json, so the settings it trained under are unknown")
    record = json.loads((cfg.run_dir / "config.json").read_text())
    bcfg = recorded_config(record["baseline"])
    if bcfg.success_terminal:
        raise SystemExit(f"{cfg.run_dir}: trained with success terminal, where the value at a success is its reward "
                         "alone; these returns bootstrap past it (runs with --baseline.success-ends off only)")
    scratch = tempfile.TemporaryDirectory()
    files = tuple(record.get("files") or [str(Path(cfg.data_dir) / f"{task}.h5")])  # the run's own data
    demos = load_data(DataConfig(files=files, max_episodes_per_file=record.get("max_episodes_per_file")),
                      Run(Path(scratch.name)), horizon=1)
    # the width the run was trained at: its own, or the one matched to the playbook's parameter count
    baseline = make_baseline(method, bcfg, demos, action_spec(demos.action_dim),
                             match_params=record.get("match_params"))
    state = load_checkpoint(cfg.run_dir / "checkpoint.pt")
    baseline.loss.load_state_dict(state["module"])
    ends = torch.cumsum(demos.episode_lengths, 0)
    whole = int(ends[ends <= cfg.max_steps][-1]) if bool((ends <= cfg.max_steps).any()) else int(ends[0])
    data = demos.storage[:whole]  # whole episodes: a cut one would end where its return's tail starts
    batch = baseline.prepare(data.clone())
    obs, act = batch["observation"], batch["action"]
    reward = batch["next", "reward"].reshape(-1).float()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        q_data = q_min(baseline.loss, obs, act)
        q_rand = q_min(baseline.loss, obs, torch.rand_like(act) * 2 - 1)
        own = baseline.actor(batch.select("observation").clone())["action"]
        q_own = q_min(baseline.loss, obs, own)
    ret = discounted_returns(reward, data["episode"].reshape(-1), bcfg.gamma)
    print(f"{cfg.run_dir} at step {state['step']}, {len(reward)} transitions")
    for name, v in [("Q(s, a_data)", q_data), ("discounted return", ret), ("Q(s, a_random)", q_rand),
                    ("Q(s, a_actor)", q_own)]:
        print(f"  {name:18s} mean {float(v.mean()):10.2f}  5% {float(v.quantile(0.05)):10.2f}  "
              f"95% {float(v.quantile(0.95)):10.2f}")
    print(f"  |Q(s, a_data) - return| mean {float((q_data - ret).abs().mean()):.2f}")
    with torch.no_grad():  # > 0: the TD term pulls Q up on the data; a Q falling anyway is pushed by another term
        print(f"  TD target - Q(s, a_data) mean {float((td_target(baseline, batch) - q_data).mean()):+.2f}")
    print(f"  actor vs data action MSE {float(((own - act) ** 2).mean()):.3f}")
    episode = data["episode"].reshape(-1)
    last = torch.ones_like(episode, dtype=torch.bool)
    last[:-1] = episode[1:] != episode[:-1]
    with torch.no_grad():
        deficit = next_action_deficit(baseline, batch, episode)
    # each episode's last next state is no state of the data: only the bootstrap reads Q there
    print(f"  Q(s, a_data) mean at episodes' last steps {float(q_data[last].mean()):.2f}, at the others "
          f"{float(q_data[~last].mean()):.2f}")
    print(f"  Q_target(s', a'_data) - bootstrap value mean {float(deficit.mean()):+.2f} "
          f"(over the {len(deficit)} steps whose episode goes on)")


if __name__ == "__main__":
    main()
