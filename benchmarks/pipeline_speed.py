"""Where the playbook's pipeline spends its time besides the loss: data, acting, and the cost of more plays.

    python benchmarks/pipeline_speed.py --threads 1                   # all three parts
    python benchmarks/pipeline_speed.py --parts scaling --threads 1

* ``data``: H-step windows sampled per second from the on-disk demonstration buffer (``window_buffer``), against
  the windows a playbook update consumes per second (batch size / step time), both in this process.
* ``acting``: per env step, the Playbook+BC policy's forward against ``PushCube-v1``'s CPU env step (a rollout
  of ``--acting-steps`` steps, each timed apart); then the same computation fused into one plain function, the
  floor that removing module overhead could reach, and that function with its tensor work (plays, primitives,
  product, clamp) under ``torch.compile``; then one forward acting for B envs at once (``--acting-batch``:
  as for a TorchRL ``ParallelEnv`` of B ManiSkill envs, or B sub-scenes of ManiSkill's GPU simulation), its cost
  per env step, forward / B, against the same single env step; then the same on a real TorchRL ``ParallelEnv``
  of B ManiSkill CPU envs (``--acting-parallel``, one process per env): the forward per env step against the
  single env step, and the policy's share of the parallel rollout's wall time.
* ``scaling``: a playbook update's time, the process's peak resident memory, and how far the updates (model,
  Adam state, activations) raise it above the loaded data, as N (plays) and M (primitives) double together,
  32/16 -> 256/128, each size in its own process.
* ``presets``: the training wall time of ``recipes/maniskill_bc.py`` under ``--preset default`` and ``--preset
  paper`` (Table 18's 3e5 steps), projected from the update times of each preset's playbook and play BC measured
  here on ``--data``'s states (the recipe pads both default files to the larger state; the evaluation's episodes
  are not included).

    python benchmarks/pipeline_speed.py --parts presets --threads 1
"""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch

from torchrl_playbook.config import DataConfig, PlaybookTrainConfig, cli, main_job_playbook

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class PipelineSpeedConfig:
    """Which parts to measure and for how long."""

    parts: tuple[str, ...] = ("data", "acting", "scaling")
    """data, acting, scaling, presets"""
    data: str = str(ROOT / "datasets" / "PushCube-v1.h5")
    """demonstration file"""
    max_episodes: int = 200
    """read at most this many episodes of it"""
    threads: Optional[int] = None
    """torch threads (default: torch's)"""
    steps: int = 20
    """timed updates / samples per measurement (after 3 untimed)"""
    acting_steps: int = 200
    """env steps of the acting rollout"""
    acting_batch: tuple[int, ...] = (1, 4, 16, 64)
    """envs acted for by one forward, B, in the acting part's batched measurement"""
    acting_parallel: tuple[int, ...] = (2, 4)
    """worker processes of the acting part's ``ParallelEnv`` rollouts (none: skip them)"""
    sizes: tuple[str, ...] = ("32x16", "64x32", "128x64", "256x128")
    """N x M of the scaling part"""
    playbook: PlaybookTrainConfig = dataclasses.field(default_factory=main_job_playbook)
    """the playbook of the data, acting and scaling parts (the main job's; ``--playbook.primitive-hidden 64
    --playbook.ib-negatives 32`` for the wider sizes of the tables before it)"""


def _demos(cfg: PipelineSpeedConfig, pcfg: PlaybookTrainConfig):
    from torchrl_playbook.pipeline import Run, load_data

    return load_data(DataConfig(files=(cfg.data,), max_episodes_per_file=cfg.max_episodes),
                     Run(Path(tempfile.mkdtemp(prefix="pipeline_speed_")), progress=False), horizon=pcfg.horizon)


def _per_call_ms(fn, n: int) -> float:
    for _ in range(3):
        fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1e3


def update_ms(pcfg: PlaybookTrainConfig, demos, steps: int) -> float:
    """Milliseconds per playbook update (sample, loss, backward, Adam) through the trainer."""
    from torchrl_playbook.objectives import PlaybookLoss
    from torchrl_playbook.pipeline import build_playbook
    from torchrl_playbook.training import OfflineTrainer

    pb = build_playbook(pcfg, demos)
    loss = PlaybookLoss(pb, pcfg.loss)
    sample = demos.window_buffer(pcfg.horizon, pcfg.batch_size).sample
    trainer = OfflineTrainer("speed", pb, loss, torch.optim.Adam(pb.parameters(), pcfg.lr), sample, steps + 3,
                             progress=False, log_every=10**9)
    trainer.run(stop_at=3)
    t = time.perf_counter()
    trainer.run()
    return (time.perf_counter() - t) / steps * 1e3


def data_part(cfg: PipelineSpeedConfig) -> None:
    pcfg = cfg.playbook
    demos = _demos(cfg, pcfg)
    rb = demos.window_buffer(pcfg.horizon, pcfg.batch_size)
    sample_ms = _per_call_ms(rb.sample, cfg.steps)
    step_ms = update_ms(pcfg, demos, cfg.steps)
    print(f"data: a batch of {pcfg.batch_size} windows of {pcfg.horizon} steps sampled in {sample_ms:.2f} ms "
          f"({pcfg.batch_size / sample_ms * 1e3:,.0f} windows/s); an update takes {step_ms:.1f} ms "
          f"({pcfg.batch_size / step_ms * 1e3:,.0f} windows/s consumed): sampling {step_ms / sample_ms:.1f}x faster "
          f"than training consumes (its share of an update: {sample_ms / step_ms:.1%})")


def _rollout(env, act, steps: int, partial_resets: bool = False) -> tuple[float, float]:
    """Seconds spent in ``act`` and in ``env.step`` over ``steps`` env steps (after 3 untimed ones). With
    ``partial_resets`` (a batched env), each env resets on its own inside the timed ``step_and_maybe_reset``;
    otherwise the env resets, untimed, when it is done."""
    from torchrl.envs.utils import step_mdp

    td = env.reset()
    policy_s = env_s = 0.0
    with torch.no_grad():
        for t in range(steps + 3):
            t0 = time.perf_counter()
            td = act(td)
            t1 = time.perf_counter()
            if partial_resets:
                _, td = env.step_and_maybe_reset(td)
                t2 = time.perf_counter()
            else:
                td = env.step(td)
                t2 = time.perf_counter()
                td = step_mdp(td)
                if bool(td.get("done", torch.zeros(1, dtype=torch.bool)).any()):
                    td = env.reset()
            if t >= 3:
                policy_s, env_s = policy_s + t1 - t0, env_s + t2 - t1
    return policy_s, env_s


def _batched_forward_s(env, policy, batch: int, steps: int) -> float:
    """Seconds per forward of ``policy`` on ``batch`` copies of the env's tensordict, its play state carried from
    call to call as a rollout carries it (a new play every H calls), one untimed env step between calls as in a
    rollout (which also takes the policy's weights out of the caches); after 3 untimed calls."""
    from torchrl.envs.utils import step_mdp

    one = env.reset()
    td = one.expand(batch).clone()
    elapsed = 0.0
    with torch.no_grad():
        for t in range(steps + 3):
            t0 = time.perf_counter()
            out = policy(td)
            if t >= 3:
                elapsed += time.perf_counter() - t0
            one = step_mdp(env.step(one.set("action", out.get("action")[:1])))
            if bool(one.get("done", torch.zeros(1, dtype=torch.bool)).any()):
                one = env.reset()
            td = one.select("observation").expand(batch).clone()  # every copy sees the env's new state
            for key in ("play_index", "play_steps_left"):
                td.set(key, out.get(("next", key)))
    return elapsed / steps


def acting_part(cfg: PipelineSpeedConfig) -> None:
    from torchrl.envs import TransformedEnv

    from torchrl_playbook.compiled import CompiledOrEager
    from torchrl_playbook.envs import ManiSkillEnv
    from torchrl_playbook.modules import Playbook
    from torchrl_playbook.modules.mcp import product_composite
    from torchrl_playbook.modules.policy import PlayBC
    from torchrl_playbook.pipeline import playbook_bc_policy

    base = ManiSkillEnv("PushCube-v1")
    pb = Playbook(dataclasses.replace(cfg.playbook.model, obs_dim=base.obs_dim, action_dim=7)).eval()
    bc = PlayBC(base.obs_dim, pb.plays.num_plays, normalizer=pb.normalizer).eval()
    policy = playbook_bc_policy(pb, bc, 0, base.action_spec)
    env = TransformedEnv(base, policy.make_tensordict_primer())
    low, high = base.action_spec.space.low, base.action_spec.space.high

    def tensor_work(obs, index):
        weights = pb.plays.weights_from_index(index)
        loc, scale = product_composite(weights, *pb.primitives(pb.normalizer(obs)), pb.primitives.group_sizes)
        return weights, loc, scale, loc.clamp(low, high)

    def make_fused(work):
        def fused(td):
            """The actor's deterministic computation as one plain function: no modules, no distribution (a
            floor for what removing overhead could reach, not an API)."""
            obs = td.get("observation")
            shape = obs.shape[:-1]
            index, left = td.get("play_index").reshape(shape), td.get("play_steps_left").reshape(shape)
            new = left <= 0
            if new.any():
                chosen = bc(obs).argmax(-1)
                index = torch.where(new, chosen, index)
                left = torch.where(new, torch.full_like(left, pb.horizon), left)
            weights, loc, scale, action = work(obs, index)
            td.set("play_index", index), td.set("play_weights", weights), td.set("loc", loc), td.set("scale", scale)
            td.set("action", action)
            td.set(("next", "play_index"), index), td.set(("next", "play_steps_left"), (left - 1).unsqueeze(-1))
            return td
        return fused

    n = cfg.acting_steps
    policy_s, env_s = _rollout(env, policy, n)
    print(f"acting: policy forward {policy_s / n * 1e3:.2f} ms per env step (a new play every H steps), env step "
          f"{env_s / n * 1e3:.2f} ms: the policy costs {policy_s / env_s:.1%} of the env step")
    policy_s, env_s = _rollout(env, make_fused(tensor_work), n)
    print(f"acting, the same computation fused into one plain function: {policy_s / n * 1e3:.2f} ms per env step, "
          f"env step {env_s / n * 1e3:.2f} ms: {policy_s / env_s:.1%} of the env step")
    work = CompiledOrEager(tensor_work)  # compiled by the rollout's first, untimed call
    c_policy_s, c_env_s = _rollout(env, make_fused(work), n)
    failed = f" (compiling failed, so this ran eagerly: {work.failed!r})" if work.failed else ""
    print(f"acting, that function's tensor work under torch.compile: {c_policy_s / n * 1e3:.2f} ms per env step, "
          f"env step {c_env_s / n * 1e3:.2f} ms: {c_policy_s / c_env_s:.1%} of the env step{failed}")
    env_ms = env_s / n * 1e3
    print(f"acting for B envs per forward, against the env step of {env_ms:.2f} ms above:")
    print("| B | forward (ms) | per env step (ms) | share of the env step |\n|---|---|---|---|")
    for b in cfg.acting_batch:
        ms = _batched_forward_s(env, policy, b, n) * 1e3
        print(f"| {b} | {ms:.2f} | {ms / b:.3f} | {ms / b / env_ms:.1%} |")
    env.close()
    if not cfg.acting_parallel:
        return
    from functools import partial

    from torchrl.envs import ParallelEnv

    print(f"acting for a ParallelEnv of B ManiSkill CPU envs (one process each, {cfg.acting_steps} steps), against "
          f"the single env step of {env_ms:.2f} ms above:")
    print("| B | forward (ms) | per env step (ms) | share of the single env step | ParallelEnv step (ms) | "
          "policy's share of the rollout's wall time |\n|---|---|---|---|---|---|")
    for b in cfg.acting_parallel:
        # num_threads: else the ParallelEnv lowers this process's threads below the single-env rows' while it runs
        penv = TransformedEnv(ParallelEnv(b, partial(ManiSkillEnv, "PushCube-v1"), num_threads=cfg.threads),
                              policy.make_tensordict_primer())
        policy_s, env_s = _rollout(penv, policy, n, partial_resets=True)
        penv.close()
        if cfg.threads:  # closing a ParallelEnv sets this process's thread count back to its initial one
            torch.set_num_threads(cfg.threads)
        ms, step_ms = policy_s / n * 1e3, env_s / n * 1e3
        print(f"| {b} | {ms:.2f} | {ms / b:.3f} | {ms / b / env_ms:.1%} | {step_ms:.2f} | "
              f"{policy_s / (policy_s + env_s):.1%} |")


def scaling_one(size: str, cfg: PipelineSpeedConfig) -> dict:
    N, M = (int(x) for x in size.split("x"))
    pcfg = dataclasses.replace(cfg.playbook, model=dataclasses.replace(cfg.playbook.model, num_plays=N,
                                                                       num_primitives=M))
    demos = _demos(cfg, pcfg)
    from load_memory import rss_kib  # benchmarks/, beside this script

    Path("/proc/self/clear_refs").write_text("5")  # restart the peak (VmHWM) from the current RSS
    before = rss_kib("VmRSS")
    ms = update_ms(pcfg, demos, cfg.steps)
    peak = rss_kib("VmHWM")
    from torchrl_playbook.pipeline import build_playbook

    params = sum(p.numel() for p in build_playbook(pcfg, demos).parameters())
    return dict(size=size, ms=ms, peak_mib=peak / 1024, growth_mib=(peak - before) / 1024, params=params)



def scaling_part(cfg: PipelineSpeedConfig, argv: list[str]) -> None:
    rows = []
    for size in cfg.sizes:  # one process each, so each peak is its own
        out = subprocess.run([sys.executable, __file__, *argv, "--scaling-child", size], capture_output=True,
                             text=True, check=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
    print("scaling: N x M | parameters | ms per update | x the first | peak RSS (MiB) | peak growth over the "
          "updates (MiB)")
    for r in rows:
        print(f"  {r['size']:>8s} | {r['params']:10,d} | {r['ms']:8.1f} | {r['ms'] / rows[0]['ms']:5.2f} | "
              f"{r['peak_mib']:7.0f} | {r['growth_mib']:6.0f}")


def play_bc_ms(hidden: int, batch_size: int, num_plays: int, demos, steps: int) -> float:
    """Milliseconds per play-BC update on ``batch_size`` of ``demos``' states, random play labels (the network
    and loss of the recipe; the state-play buffer's sampling left out)."""
    from tensordict import TensorDict

    from torchrl_playbook.modules.policy import PlayBC
    from torchrl_playbook.objectives import PlayBCLoss

    bc = PlayBC(demos.obs_dim, num_plays, hidden=hidden)
    loss = PlayBCLoss(bc.td_module())
    opt = torch.optim.Adam(bc.parameters(), 3e-4)
    states = demos.step_buffer(batch_size).sample().get("observation")
    batch = TensorDict(observation=states, play_index=torch.randint(num_plays, (batch_size,)), batch_size=[batch_size])

    def step():
        opt.zero_grad()
        sum(v for k, v in loss(batch).items() if k.startswith("loss_")).backward()
        opt.step()

    return _per_call_ms(step, steps)


def presets_part(cfg: PipelineSpeedConfig) -> None:
    from torchrl_playbook.config import PLAYBOOK_BC_PRESETS, PlaybookBCConfig, replace

    bc_times: dict[tuple, float] = {}  # one measurement per play-BC network and batch
    for name in ("default", "paper"):
        c = replace(PlaybookBCConfig(), PLAYBOOK_BC_PRESETS[name])
        demos = _demos(cfg, c.playbook)
        pb_ms = update_ms(c.playbook, demos, cfg.steps)
        key = (c.play_bc.hidden, c.play_bc.batch_size, c.playbook.model.num_plays)
        if key not in bc_times:
            bc_times[key] = play_bc_ms(*key, demos, 10 * cfg.steps)
        bc_ms = bc_times[key]
        tasks = 1 if c.play_bc.task_conditioned else len(c.data.files)  # one selector per task, or one for all
        pb_h, bc_h = c.playbook.steps * pb_ms / 3.6e6, tasks * c.play_bc.steps * bc_ms / 3.6e6
        print(f"preset {name}: playbook {c.playbook.steps:,} updates x {pb_ms:.1f} ms = {pb_h:.2f} h; play BC "
              f"{c.play_bc.steps:,} updates x {tasks} tasks x {bc_ms:.2f} ms = {bc_h:.2f} h; training "
              f"{pb_h + bc_h:.2f} h (evaluation not included)")


def main(argv=None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    child = None
    if "--scaling-child" in argv:
        i = argv.index("--scaling-child")
        child, argv = argv[i + 1], argv[:i] + argv[i + 2:]
    cfg = cli(PipelineSpeedConfig, argv=argv, description=__doc__.split("\n\n")[0])
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    if child:
        print(json.dumps(scaling_one(child, cfg)))
        return
    print(f"torch threads {torch.get_num_threads()}")
    unknown = set(cfg.parts) - {"data", "acting", "scaling", "presets"}
    if unknown:
        raise SystemExit(f"--parts: unknown {sorted(unknown)}; known: data, acting, scaling, presets")
    if "data" in cfg.parts:
        data_part(cfg)
    if "acting" in cfg.parts:
        acting_part(cfg)
    if "scaling" in cfg.parts:
        scaling_part(cfg, argv)
    if "presets" in cfg.parts:
        presets_part(cfg)


if __name__ == "__main__":
    main()
