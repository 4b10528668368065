"""How well does a trained Psi tell the plays apart? Its Q(s, g, .) on relabelled state-play windows of a
maniskill_plan run folder, by how far the goal is (eta windows ahead, as the relabelling draws it), beside
Playbook+GCBC's choice on the same windows.

    python benchmarks/psi_separation.py --run-dir results/play_table/runs/seed0_pb30k --samples 4000

Per goal distance it prints: the mean Q of the play the data used; what discounting says that Q should be
(gamma ** (eta - 1): the goal is reached at the end of the eta-th window); the mean spread of Q over the plays
(max - min); the median gap between the best two plays; V(s, g); how often argmax Q, Psi-BCQ (argmax Q among the
plays the actor supports), IQL's own policy (its actor, advantage-weighted regression) and GCBC choose the data's
play. Where the folder holds Delta (checkpoints/delta.pt), also how often its likeliest play is the data's, and
how often the better by Q of 2 plays sampled from it (beam search's choice with ``--beam.score first`` and
expansion 2) is: here from the window's state alone, without the earlier transitions an episode gives it.
With reward 1 at the goal and gamma 0.99 per window, one window nearer is worth about 0.01 of Q: a Q less
precise than that ranks the plausible plays close to arbitrarily.
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch

from torchrl_playbook.config import cli
from torchrl_playbook.data.goals import goal_buffer
from torchrl_playbook.modules.policy import PlayBC
from torchrl_playbook.objectives.psi import PsiConfig
from torchrl_playbook.pipeline import load_plan_folder
from torchrl_playbook.pipeline.plan import build_delta, build_psi
from torchrl_playbook.planning import PsiBCQ
from torchrl_playbook.planning.delta import DeltaConfig
from torchrl_playbook.training.trainer import load_checkpoint

BUCKETS = ((1, 1), (2, 3), (4, 7), (8, 15), (16, 10**9))


@dataclass
class SeparationConfig:
    """Psi's play separation on a planning run's own data."""

    run_dir: str = "results/play_table/runs/seed0_pb30k"
    """a maniskill_plan run folder with checkpoints/playbook.pt, psi.pt and (optionally) gcbc.pt"""
    samples: int = 4000
    """relabelled windows drawn (same-episode goals only)"""
    bcq_threshold: float = 0.3
    """Psi-BCQ's support threshold"""
    seed: int = 0


def main(argv=None) -> None:
    cfg = cli(SeparationConfig, argv=argv, description=__doc__)
    torch.manual_seed(cfg.seed)
    run_dir = Path(cfg.run_dir)
    with tempfile.TemporaryDirectory() as tmp:
        config, playbook, state_play = load_plan_folder(run_dir, tmp)
        obs_dim = playbook.config.obs_dim
        psi_model = PsiConfig(**config["psi"]["model"])
        psi = build_psi(psi_model, state_play.num_plays, playbook)
        psi_ckpt = load_checkpoint(run_dir / "checkpoints" / "psi.pt")
        psi.load_state_dict(psi_ckpt["module"])
        psi.eval()
        gcbc = None
        if (run_dir / "checkpoints" / "gcbc.pt").exists():
            gcbc = PlayBC(obs_dim, state_play.num_plays, goal_dim=obs_dim,
                          hidden=config["gcbc"]["hidden"], normalizer=playbook.normalizer)
            gcbc.load_state_dict(load_checkpoint(run_dir / "checkpoints" / "gcbc.pt")["module"])
            gcbc.eval()
        delta = None
        if (run_dir / "checkpoints" / "delta.pt").exists():
            delta = build_delta(DeltaConfig(**config["delta"]["model"]), state_play.num_plays, playbook)
            delta.load_state_dict(load_checkpoint(run_dir / "checkpoints" / "delta.pt")["module"])
            delta.eval()
        batch = goal_buffer(state_play, cfg.samples, p=config["psi"]["goal_p"], other_episode=0.0).sample()
        with torch.no_grad():
            q = psi.q_values(batch["observation"], batch["goal"])
            v = psi.distance_value(batch["observation"], batch["goal"])
            actor_choice = psi.play_logits(batch["observation"], batch["goal"]).argmax(-1)
            bcq_choice = PsiBCQ(psi, cfg.bcq_threshold)(batch["observation"], batch["goal"])
            bc_choice = None if gcbc is None else gcbc(batch["observation"], goal=batch["goal"]).argmax(-1)
            delta_top = pair_choice = None
            if delta is not None:
                obs = batch["observation"][:, :delta.state_dim]
                logits = delta.start(delta.state_tokens(obs))[0][:, :delta.num_plays]
                delta_top = logits.argmax(-1)
                gen = torch.Generator().manual_seed(cfg.seed)
                pair = torch.multinomial(torch.softmax(logits, -1), 2, replacement=False, generator=gen)
                pair_choice = pair.gather(1, q.gather(1, pair).argmax(-1, keepdim=True)).squeeze(-1)
    played, eta = batch["play_index"].long(), batch["goal_steps"]
    top2 = q.topk(2, -1).values
    gamma = psi_model.gamma
    print(f"{run_dir}: Psi trained {psi_ckpt['step']} steps, "
          f"{cfg.samples} windows, {state_play.num_plays} plays\n")
    print("| goal windows ahead | windows | Q of the data's play | gamma^(eta-1) | Q spread over plays | "
          "best-two gap (median) | V(s, g) | argmax Q = data's play | Psi-BCQ = data's play | "
          "IQL actor = data's play | GCBC = data's play | Delta's likeliest = data's play | "
          "Q-best of Delta's pair = data's play |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for lo, hi in BUCKETS + ((1, 10**9),):
        m = (eta >= lo) & (eta <= hi)
        if not m.any():
            continue
        qd = q[m].gather(-1, played[m, None]).squeeze(-1)
        ideal = gamma ** (eta[m].float() - 1)
        agree = (q[m].argmax(-1) == played[m]).float().mean()
        actor = (actor_choice[m] == played[m]).float().mean()
        bcq = (bcq_choice[m] == played[m]).float().mean()
        bc, dtop, dpair = (("—" if c is None else f"{(c[m] == played[m]).float().mean():.3f}")
                           for c in (bc_choice, delta_top, pair_choice))
        label = f"{lo}" if lo == hi else (f"{lo}-{hi}" if hi < 10**9 else (f">= {lo}" if lo > 1 else "all"))
        print(f"| {label} | {int(m.sum())} | {qd.mean():.4f} | {ideal.mean():.4f} | "
              f"{(q[m].max(-1).values - q[m].min(-1).values).mean():.4f} | "
              f"{(top2[m, 0] - top2[m, 1]).median():.4f} | {v[m].mean():.4f} | {agree:.3f} | {bcq:.3f} | "
              f"{actor:.3f} | {bc} | {dtop} | {dpair} |")


if __name__ == "__main__":
    main()
