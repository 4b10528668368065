"""PlaybookLoss: eq. 3 + c3 * IB (eq. 5) + c4 * beta-VAE, each term its own ``loss_*`` entry.

Per window (s_t, a_{t:t+H}, s_{t+H}) with raw weights w, nearest play w_hat = B[id(w)]:

* ``loss_nll``        -mean_k log pi_hat(a_{t+k} | s_{t+k}, w_hat)   (straight-through gradient to w)
* ``loss_codebook``   c1 * ||sg[w] - w_hat||^2                         (moves the plays)
* ``loss_commitment`` c2 * ||w - sg[w_hat]||^2                         (keeps w near its play)
* ``loss_ib``         c3 * -(log p_xi(z^s | s_t, z^a) - log E_{z^a'} p_xi(z^s | s_t, z^a') - beta KL(p_psi || N(0, I)))
  with z^s = the state VAE's latent of s_{t+H} (detached: the VAE is trained only by its own loss) and the
  expectation over z^a' estimated with the other windows of the batch;
* ``loss_vae``        c4 * (reconstruction + beta_vae * KL) of the state VAE on s_t and s_{t+H}.
* ``loss_anchor``     (only with ``kept``) weight * ||w - w_ref||^2 on the batch's kept old rows, w_ref being a frozen
  reference's raw play vector zero-padded to w's width (:class:`KeptRows`).
  :meth:`PlaybookLoss.window_nll` gives the first term per window, without gradient.

Ablations (sec 6.5): ``alpha`` is ``ib_beta=0`` (no KL penalty), ``beta`` is ``c3=0`` (no IB), ``gamma`` and
``delta`` are switches of :class:`~torchrl_playbook.modules.PlaybookConfig`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Optional

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_playbook.checks import check_range, positive, run_checks
from torchrl_playbook.compiled import CompiledOrEager
from torchrl_playbook.modules.encoders import gaussian_log_prob, kl_to_standard_normal
from torchrl_playbook.modules.playbook import Playbook


@dataclass
class PlaybookLossConfig:
    """Weights and estimator sizes of :class:`PlaybookLoss` (sec 3, eq. 3 and 5)."""

    c1: float = 1.0
    """codebook weight"""
    c2: float = 0.25
    """commitment weight"""
    c3: float = 0.1
    """IB weight (0: ablation beta)"""
    c4: float = 0.1
    """state-VAE weight"""
    ib_beta: float = 1e-2
    """KL penalty of the IB (0: ablation alpha)"""
    vae_beta: float = 1e-3
    """beta of the state beta-VAE"""
    ib_negatives: int = 32
    """latents of the batch in the IB marginal's estimate (the window's own and K - 1 others)"""

    def __post_init__(self):
        run_checks(self)

    def check(self) -> None:
        for name in ("c1", "c2", "c3", "c4", "ib_beta", "vae_beta"):
            check_range(self, name, 0)
        positive(self, "ib_negatives")


@dataclass
class KeptRows:
    """How :class:`PlaybookLoss` treats the batch's kept rows in a continual-learning step
    (:func:`~torchrl_playbook.pipeline.extend.train_extension`): the rows where the batch's boolean ``"kept"`` entry
    is True (:class:`~torchrl_playbook.pipeline.extend.MixedSampler` writes it: the kept old data, and with
    ``--extension.anchor-explained`` the step's own windows the playbook before the step already explains), or
    rows ``[rows_from:]`` of a batch without that entry.

    With ``reference`` and ``weight`` > 0, the anchor term ``loss_anchor``: ``weight`` times the squared distance
    between those rows' raw play vector w and ``reference(observation, action)`` (the raw observations and
    actions, without gradient; zero-padded to w's width), averaged over the rows and summed over the primitives.
    With ``old_plays``, those rows are quantized among the first ``old_plays`` plays only (the plays before the
    step), so they neither choose nor train the step's new plays; they act with a frozen play, so their NLL sends
    no straight-through gradient into w either (only the commitment and the anchor move their w).
    """

    rows_from: int
    reference: Optional[Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = None
    weight: float = 0.0
    old_plays: Optional[int] = None

    def mask(self, tensordict: TensorDictBase) -> torch.Tensor:
        """[B] True on the batch's kept rows."""
        if "kept" in tensordict.keys():
            return tensordict.get("kept").bool()
        rows = torch.arange(tensordict.shape[0], device=tensordict.device)
        return rows >= self.rows_from


class PlaybookLoss(LossModule):
    """Loss of a :class:`~torchrl_playbook.modules.Playbook` on windows from ``Demonstrations.window_buffer``.

    Args:
        playbook: the networks.
        config: the weights (:class:`PlaybookLossConfig`; its defaults when None).
        compile: run the NLL term (primitives, MCP product, log-density: the largest) under ``torch.compile``,
            eagerly if compiling fails (:class:`~torchrl_playbook.compiled.CompiledOrEager`). Same loss within
            float tolerance; measured by ``benchmarks/loss_speed.py --compile``.
        kept: the kept old rows of a continual-learning step and what is done with them (:class:`KeptRows`); every
            row is treated alike when None.
        **overrides: fields of the config to replace, e.g. ``PlaybookLoss(pb, c3=0.0)`` (ablation beta).
            ``ib_negatives`` set to the batch size gives the paper's estimate; fewer cost less (the pair term
            is O(B K)).
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads.

        Attributes:
            observation: s_t, [B, D].
            action: a_{t:t+H}, [B, H, A].
            window_observation: s_{t:t+H}, [B, H, D].
            next_observation: s_{t+H}, [B, D].
        """

        observation: NestedKey = "observation"
        action: NestedKey = "action"
        window_observation: NestedKey = ("window", "observation")
        next_observation: NestedKey = ("next", "observation")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, playbook: Playbook, config: Optional[PlaybookLossConfig] = None, compile: bool = False,
                 kept: Optional[KeptRows] = None, **overrides):
        super().__init__()
        self.kept = kept
        self.config = dataclasses.replace(config or PlaybookLossConfig(), **overrides)
        self.playbook = playbook
        self.actor = playbook.composite_actor()
        c = self.config
        self.c1, self.c2, self.c3, self.c4 = c.c1, c.c2, c.c3, c.c4
        self.ib_beta, self.vae_beta, self.ib_negatives = c.ib_beta, c.vae_beta, c.ib_negatives
        self._nll = CompiledOrEager(self._window_nll) if compile else self._window_nll

    @property
    def in_keys(self):
        k = self.tensor_keys
        return [k.observation, k.action, k.window_observation, k.next_observation]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    # -- terms, each usable alone ----------------------------------------------------------------------------
    def encode(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        pb = self.playbook
        obs = pb.normalizer(tensordict.get(self.tensor_keys.observation))
        w, z, z_loc, z_scale = pb.embedding(obs, tensordict.get(self.tensor_keys.action))
        limit = None
        if self.kept is not None and self.kept.old_plays is not None:
            kept = self.kept.mask(tensordict).to(w.device)
            limit = torch.full(w.shape[:-1], pb.plays.num_plays, dtype=torch.long, device=w.device)
            limit[kept] = self.kept.old_plays
        w_st, index, play = pb.plays(w, limit)
        if limit is not None:
            # a kept row acts with a frozen old play, so its NLL is constant: the straight-through gradient it
            # would send into w (large on the new primitives, whose precision is high) only moves old windows
            w_st = torch.where(kept.unsqueeze(-1), play.detach(), w_st)
        return dict(obs=obs, w=w, w_st=w_st, index=index, play=play, z=z, z_loc=z_loc, z_scale=z_scale)

    def nll_loss(self, tensordict: TensorDictBase, enc: dict) -> tuple[torch.Tensor, dict]:
        nll, scale = self._nll(tensordict.get(self.tensor_keys.window_observation), enc["w_st"],
                               tensordict.get(self.tensor_keys.action))
        meta = {"action_scale": scale.mean().detach()} if scale is not None else {}
        return nll, meta

    def _window_nll(self, window_observation: torch.Tensor, play_weights: torch.Tensor, actions: torch.Tensor
                    ) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
        """-log pi(a_{t:t+H} | s_{t:t+H}, play) averaged over the windows' steps, and the composite's scale."""
        log_prob, scale = self._window_log_prob(window_observation, play_weights, actions)
        return -log_prob.mean(), scale

    def _window_log_prob(self, window_observation: torch.Tensor, play_weights: torch.Tensor, actions: torch.Tensor
                         ) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
        """log pi(a_{t+k} | s_{t+k}, play) per window and step, [B, H], and the composite's scale."""
        B, H = actions.shape[:2]  # [B, H, A]
        td = TensorDict(observation=window_observation, play_weights=play_weights.unsqueeze(1).expand(B, H, -1),
                        batch_size=[B, H])
        return self.actor.get_dist(td).log_prob(actions), td.get("scale", None)

    @torch.no_grad()
    def window_nll(self, tensordict: TensorDictBase) -> torch.Tensor:
        """[B] each window's -log pi(a_{t:t+H} | s_{t:t+H}, nearest play), averaged over its steps, without
        gradient, in the playbook's current mode (eval: the action encoder's mean)."""
        log_prob, _ = self._window_log_prob(tensordict.get(self.tensor_keys.window_observation),
                                            self.encode(tensordict)["w_st"], tensordict.get(self.tensor_keys.action))
        return -log_prob.mean(-1)

    def vq_losses(self, enc: dict) -> tuple[torch.Tensor, torch.Tensor]:
        w, play = enc["w"], enc["play"]
        plays = self.playbook.plays
        if plays.isolated:  # an isolated play neither reads nor pulls w outside its own primitives
            support = plays.support[enc["index"]]
            w, play = w * support, play * support
        codebook = (w.detach() - play).pow(2).sum(-1).mean()
        commitment = (w - play.detach()).pow(2).sum(-1).mean()
        return codebook, commitment

    def ib_others(self, batch_size: int, device=None) -> torch.Tensor:
        """Indices of the K - 1 windows whose latents estimate the marginal (shared by every row); with K >= B
        every window, so that each row averages over all B latents (its own counted once): the paper's estimate."""
        K = min(batch_size, self.ib_negatives)
        if K == batch_size:
            return torch.arange(batch_size, device=device)
        return torch.randperm(batch_size, device=device)[: K - 1]

    def ib_mutual_information(self, z_s: torch.Tensor, observation: torch.Tensor, z: torch.Tensor,
                              others: torch.Tensor) -> torch.Tensor:
        """Per-window estimate of log p_xi(z^s_i | s_i, z^a_i) - log E_{z^a}[p_xi(z^s_i | s_i, z^a)], [B].

        The expectation averages p_xi over the window's own latent and those of ``others``; where a window's own
        index is among ``others`` that pair is counted once, so each row averages over the latents it really has.
        """
        B = observation.shape[0]
        joint = gaussian_log_prob(z_s, *self.playbook.latent_mapping(observation, z))  # [B]
        log_p = gaussian_log_prob(z_s.unsqueeze(1), *self.playbook.latent_mapping.pairwise(observation, z[others]))
        own = others.unsqueeze(0) == torch.arange(B, device=z.device).unsqueeze(1)  # [B, K-1]
        log_p = log_p.masked_fill(own, -torch.inf)
        terms = 1 + (~own).sum(1)  # latents in each row's average
        marginal = torch.logsumexp(torch.cat([joint.unsqueeze(1), log_p], 1), dim=1) - terms.to(joint.dtype).log()
        return joint - marginal

    def ib_loss(self, tensordict: TensorDictBase, enc: dict, others: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, dict]:
        """-(MI estimate - ib_beta * KL(p_psi || N(0, I))) (eq. 5); ``others`` defaults to :meth:`ib_others`."""
        pb = self.playbook
        next_obs = pb.normalizer(tensordict.get(self.tensor_keys.next_observation))
        with torch.no_grad():
            z_s = pb.state_vae.encode(next_obs)  # [B, Zs]
        obs, z = enc["obs"], enc["z"]
        if others is None:
            others = self.ib_others(obs.shape[0], z.device)
        mi = self.ib_mutual_information(z_s, obs, z, others).mean()
        kl = kl_to_standard_normal(enc["z_loc"], enc["z_scale"]).mean()
        return -(mi - self.ib_beta * kl), {"ib_mi": mi.detach(), "ib_kl": kl.detach()}

    def vae_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        pb = self.playbook
        states = torch.cat([
            pb.normalizer(tensordict.get(self.tensor_keys.observation)),
            pb.normalizer(tensordict.get(self.tensor_keys.next_observation)),
        ])
        loss, recon, kl = pb.state_vae.loss(states, self.vae_beta)
        return loss, {"vae_recon": recon.detach(), "vae_kl": kl.detach()}

    def anchor_loss(self, tensordict: TensorDictBase, enc: dict) -> torch.Tensor:
        """The anchor term's distance (before its weight, :class:`KeptRows`), on w as :meth:`encode` gave it."""
        a, keys = self.kept, self.tensor_keys
        rows = a.mask(tensordict).to(enc["w"].device)
        if not rows.any():
            return enc["w"].new_zeros(())
        w = enc["w"][rows]
        with torch.no_grad():
            ref = a.reference(tensordict.get(keys.observation)[rows], tensordict.get(keys.action)[rows])
        ref = torch.nn.functional.pad(ref, (0, w.shape[-1] - ref.shape[-1]))
        return (w - ref).pow(2).sum(-1).mean()

    # -- the whole loss --------------------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        enc = self.encode(tensordict)
        nll, meta = self.nll_loss(tensordict, enc)
        codebook, commitment = self.vq_losses(enc)
        out = {
            "loss_nll": nll,
            "loss_codebook": self.c1 * codebook,
            "loss_commitment": self.c2 * commitment,
        }
        if self.c3 > 0:
            ib, ib_meta = self.ib_loss(tensordict, enc)
            out["loss_ib"] = self.c3 * ib
            meta.update(ib_meta)
        if self.c4 > 0:
            vae, vae_meta = self.vae_loss(tensordict)
            out["loss_vae"] = self.c4 * vae
            meta.update(vae_meta)
        if self.kept is not None and self.kept.reference is not None and self.kept.weight > 0:
            out["loss_anchor"] = self.kept.weight * self.anchor_loss(tensordict, enc)
        plays = self.playbook.plays
        meta["perplexity"] = plays.perplexity(enc["index"])
        meta["dead_plays"] = (plays.usage < 1.0 / (10 * plays.num_plays)).sum().float()
        out.update(meta)
        return TensorDict(out, batch_size=[])

    @torch.no_grad()
    def reseed_dead_plays(self, tensordict: TensorDictBase) -> int:
        """Re-seed plays the batch statistics call dead onto raw vectors w of this batch (with ``kept.old_plays``,
        of its new rows only: kept rows cannot choose a new play); returns how many."""
        pb = self.playbook
        if self.kept is not None and self.kept.old_plays is not None:
            tensordict = tensordict[~self.kept.mask(tensordict)]
            if not tensordict.shape[0]:
                return 0
        w, *_ = pb.embedding(pb.normalizer(tensordict.get(self.tensor_keys.observation)),
                             tensordict.get(self.tensor_keys.action))
        return pb.plays.reseed_dead(w)


def total_loss(loss_td: TensorDictBase) -> torch.Tensor:
    """Sum of the ``loss_*`` entries (metrics without the prefix are only logged)."""
    return sum(v for k, v in loss_td.items() if k.startswith("loss_"))
