"""Networks of the playbook's embedding model and of its information-bottleneck objective (sec 3.1, 3.3).

* :class:`StateActionEmbedding` (theta, with the action encoder psi): s_t and a_{t:t+H} are encoded separately,
  the action sequence into a Gaussian action latent z^a (p_psi(z^a | a_{t:t+H})), and both are projected to the
  raw play weights w in R^M. Continual play learning (sec 4.1) adds :class:`EmbeddingBranch` es whose outputs
  are added to the original one's (:meth:`StateActionEmbedding.grow`).
* :class:`LatentMapping` (xi): p_xi(z^{s_{t+H}} | s_t, z^a), a diagonal Gaussian.
* :class:`StateVAE`: a beta-VAE on states whose encoder gives the state latent z^s.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F
from torchrl.modules import MLP


def mlp(in_features: int, out_features: int, hidden: int, depth: int = 2) -> MLP:
    """TorchRL's ``MLP``: ``depth`` hidden layers of width ``hidden``, SiLU between them."""
    return MLP(in_features=in_features, out_features=out_features, num_cells=[hidden] * depth, activation_class=nn.SiLU)


class GaussianMLP(nn.Module):
    """x -> (loc, scale) of a diagonal Gaussian."""

    def __init__(self, in_features: int, out_features: int, hidden: int, depth: int = 2, min_scale: float = 1e-3):
        super().__init__()
        self.net = mlp(in_features, 2 * out_features, hidden, depth)
        self.min_scale = min_scale

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, raw = self.net(x).chunk(2, -1)
        return loc, F.softplus(raw) + self.min_scale


def gaussian_log_prob(x: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Log density of a diagonal Gaussian, summed over the last dimension."""
    return torch.distributions.Normal(loc, scale).log_prob(x).sum(-1)


def kl_to_standard_normal(loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """KL(N(loc, scale^2) || N(0, I)), summed over the last dimension."""
    return 0.5 * (loc.pow(2) + scale.pow(2) - 1.0 - 2.0 * scale.log()).sum(-1)


class Restandardize(nn.Module):
    """``x * gain + shift``, fixed: inputs standardized with one set of statistics (the playbook's normalizer),
    re-standardized to another's. Identity until :meth:`set`.

    Continual play learning gives each growth's networks the statistics of the data they train on: under the first
    task's statistics a later task's states can lie thousands of standard deviations out (a dimension nearly
    constant in the first task), which saturates any network fed with them.
    """

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("gain", torch.ones(dim))
        self.register_buffer("shift", torch.zeros(dim))

    @torch.no_grad()
    def set(self, old_loc: torch.Tensor, old_scale: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> None:
        """From inputs ``(s - old_loc) / old_scale`` to ``(s - loc) / scale``."""
        self.gain.copy_(old_scale / scale)
        self.shift.copy_((old_loc - loc) / scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gain + self.shift


class InputBound(nn.Module):
    """A network whose standardized inputs may be clipped to +-``input_clip`` (continual learning's
    ``base_input_clip``). The bound is the buffer ``input_bound`` (inf: none), so checkpoints carry it; a
    checkpoint written before it was saved loads with the module's current bound."""

    def _init_input_bound(self) -> None:
        self.register_buffer("input_bound", torch.tensor(float("inf")))
        self._clip: float | None = None  # the buffer's value as a float, so a forward never reads the tensor back

    @property
    def input_clip(self) -> float | None:
        return self._clip

    @input_clip.setter
    def input_clip(self, value: float | None) -> None:
        self.input_bound.fill_(float("inf") if value is None else float(value))
        self._clip = None if value is None else float(value)

    def bounded(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` clipped to +-``input_clip`` (``x`` itself when there is no bound)."""
        return x if self._clip is None else x.clamp(-self._clip, self._clip)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        state_dict.setdefault(prefix + "input_bound", self.input_bound.clone())
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        bound = float(self.input_bound)
        self._clip = None if bound == float("inf") else bound


class EmbeddingBranch(InputBound):
    """A new embedding model of continual play learning: (s_t, a_{t:t+H}) -> raw play logits [..., M'].

    Shaped like :class:`StateActionEmbedding` (state encoder, action encoder, projection) but deterministic: its
    action encoder is a plain MLP, as the IB terms and the action latent z^a stay those of the original model.
    The projection's last layer starts at zero, so a new branch adds exactly 0 to the logits it extends. Its
    states pass through its own :class:`Restandardize` first.
    """

    def __init__(self, obs_dim: int, action_dim: int, horizon: int, num_outputs: int, action_latent_dim: int,
                 hidden: int = 256):
        super().__init__()
        self.restandardize = Restandardize(obs_dim)
        self._init_input_bound()  # set once a later growth freezes it
        self.state_encoder = nn.Sequential(mlp(obs_dim, hidden, hidden, 1), nn.SiLU())
        self.action_encoder = mlp(horizon * action_dim, action_latent_dim, hidden)
        self.projection = mlp(hidden + action_latent_dim, num_outputs, hidden, 1)
        nn.init.zeros_(self.projection[-1].weight)
        nn.init.zeros_(self.projection[-1].bias)

    @property
    def num_outputs(self) -> int:
        return self.projection[-1].out_features

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = self.bounded(self.restandardize(observation))
        return self.projection(torch.cat([self.state_encoder(x),
                                          self.action_encoder(action.flatten(-2))], -1))


class StateActionEmbedding(InputBound):
    """(s_t, a_{t:t+H}) -> raw play weights w [..., M], with the action latent it went through.

    After :meth:`grow` (FOSTER-style extension, sec 4.1), the extended embedding model adds the logits of the
    original projection (zero-padded to the new M) and of every :class:`EmbeddingBranch`, and w is their sigmoid.
    """

    def __init__(self, obs_dim: int, action_dim: int, horizon: int, num_primitives: int, action_latent_dim: int,
                 hidden: int = 256):
        super().__init__()
        self.horizon = horizon
        self.state_encoder = nn.Sequential(mlp(obs_dim, hidden, hidden, 1), nn.SiLU())
        self.action_encoder = GaussianMLP(horizon * action_dim, action_latent_dim, hidden)  # psi
        self.projection = mlp(hidden + action_latent_dim, num_primitives, hidden, 1)
        self.branches = nn.ModuleList()  # embedding models added by grow()
        self._init_input_bound()  # on the original model's standardized inputs

    @property
    def num_outputs(self) -> int:
        """M: the size of w."""
        return self.branches[-1].num_outputs if len(self.branches) else self.projection[-1].out_features

    def forward(self, observation: torch.Tensor, action: torch.Tensor):
        """observation [..., D], action [..., H, A] -> (w, z^a, z^a loc, z^a scale).

        z^a is a reparameterized sample while the action encoder is in training mode and the mean in eval mode
        (conversion, acting; a frozen encoder during continual play learning).
        """
        z_loc, z_scale = self.action_encoder(action.flatten(-2))
        z = z_loc + z_scale * torch.randn_like(z_loc) if self.action_encoder.training else z_loc
        logits = self.projection(torch.cat([self.state_encoder(self.bounded(observation)), z], -1))
        if len(self.branches):
            w = self._extended(logits, observation, action)
        else:
            w = torch.sigmoid(logits)  # in the plays' range
        return w, z, z_loc, z_scale

    def _extended(self, logits: torch.Tensor, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """sigmoid(original logits, zero-padded, + every branch's logits, zero-padded), [..., M].

        Computed per group of dimensions (the original M, then each growth's new ones), each group a tensor of its
        own: the original group is then sigmoid(logits + branches), the same operation on a tensor of the same
        layout as without branches, so while the branches output 0 (right after :meth:`grow`) w on the original
        dimensions is bit-identical to the unextended model's.
        """
        sources = [logits] + [b(observation, action) for b in self.branches]
        edges = sorted({0, *(s.shape[-1] for s in sources)})
        parts = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            group = [s[..., lo:hi] for s in sources if s.shape[-1] >= hi]
            total = group[0]
            for g in group[1:]:
                total = total + g
            parts.append(torch.sigmoid(total))
        return torch.cat(parts, -1)

    def _branch(self, num_outputs: int) -> EmbeddingBranch:
        first = self.state_encoder[0][0]
        ref = first.weight
        return EmbeddingBranch(first.in_features, self.action_encoder.net[0].in_features // self.horizon,
                               self.horizon, num_outputs, self.action_encoder.net[-1].out_features // 2,
                               first.out_features).to(device=ref.device, dtype=ref.dtype)

    def grow(self, new_outputs: int, spread_new: bool = False) -> list[nn.Parameter]:
        """Add a new embedding model (:class:`EmbeddingBranch`) over M + ``new_outputs`` dimensions.

        The original networks are left as they are (same parameter objects); the branch starts at zero, so w on
        the old dimensions is unchanged and the new dimensions start at sigmoid(0) = 0.5. With ``spread_new``
        the branch's rows for the new dimensions start as a freshly initialized layer instead, so w varies there
        from the first step and plays placed on a batch's w start apart (the old dimensions still start at 0).
        Returns its parameters.
        """
        M = self.num_outputs
        branch = self._branch(M + new_outputs)
        if spread_new and new_outputs:
            fresh = nn.Linear(branch.projection[-1].in_features, new_outputs)
            with torch.no_grad():
                branch.projection[-1].weight[M:] = fresh.weight
                branch.projection[-1].bias[M:] = fresh.bias
        self.branches.append(branch)
        return list(branch.parameters())

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        """Take the layout of a checkpoint saved after :meth:`grow` (original M, ``branches.k`` with M_k).

        So it loads into ``StateActionEmbedding(..., M + m, ...)`` (what ``Playbook(PlaybookConfig(**cfg))``
        builds from the updated config); only when the final M agrees, otherwise the usual size-mismatch error
        reports. Re-created layers are allocated under a forked RNG, so loading draws no random numbers.
        """
        last = len(self.projection) - 1
        key = f"{prefix}projection.{last}.weight"
        if key in state_dict:
            saved = [state_dict[key].shape[0]]
            while f"{prefix}branches.{len(saved) - 1}.projection.{last}.weight" in state_dict:
                saved.append(state_dict[f"{prefix}branches.{len(saved) - 1}.projection.{last}.weight"].shape[0])
            current = [self.projection[-1].out_features] + [b.num_outputs for b in self.branches]
            if saved != current and saved[-1] == self.num_outputs:
                with torch.random.fork_rng(devices=[]):
                    old = self.projection[-1]
                    self.projection[-1] = nn.Linear(old.in_features, saved[0]).to(device=old.weight.device,
                                                                                  dtype=old.weight.dtype)
                    self.branches = nn.ModuleList(self._branch(m) for m in saved[1:])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


class LatentMapping(nn.Module):
    """p_xi(z^{s_{t+H}} | s_t, z^a) as a diagonal Gaussian.

    The first layer is split into a state part and a latent part (the same linear map on the concatenation),
    so :meth:`pairwise` can score every (s_i, z^a_j) pair of a batch at the cost of one broadcast sum.
    """

    def __init__(self, obs_dim: int, action_latent_dim: int, state_latent_dim: int, hidden: int = 256):
        super().__init__()
        self.state_in = nn.Linear(obs_dim, hidden)
        self.latent_in = nn.Linear(action_latent_dim, hidden, bias=False)
        self.head = GaussianMLP(hidden, state_latent_dim, hidden, depth=1)

    def forward(self, observation: torch.Tensor, action_latent: torch.Tensor):
        return self.head(F.silu(self.state_in(observation) + self.latent_in(action_latent)))

    def pairwise(self, observation: torch.Tensor, action_latent: torch.Tensor):
        """observation [B, D], action_latent [K, Z] -> (loc, scale) [B, K, Zs] for every pair."""
        h = self.state_in(observation).unsqueeze(1) + self.latent_in(action_latent).unsqueeze(0)
        return self.head(F.silu(h))


class StateVAE(nn.Module):
    """beta-VAE on (normalized) states: encoder q(z^s | s), decoder with unit-variance Gaussian likelihood."""

    def __init__(self, obs_dim: int, state_latent_dim: int, hidden: int = 256):
        super().__init__()
        self.encoder = GaussianMLP(obs_dim, state_latent_dim, hidden)
        self.decoder = mlp(state_latent_dim, obs_dim, hidden)

    def encode(self, observation: torch.Tensor, sample: bool = True) -> torch.Tensor:
        loc, scale = self.encoder(observation)
        return loc + scale * torch.randn_like(loc) if sample else loc

    def loss(self, observation: torch.Tensor, beta: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(reconstruction + beta * KL, reconstruction, KL), averaged over the batch."""
        loc, scale = self.encoder(observation)
        z = loc + scale * torch.randn_like(loc)
        recon = 0.5 * (self.decoder(z) - observation).pow(2).sum(-1).mean()
        kl = kl_to_standard_normal(loc, scale).mean()
        return recon + beta * kl, recon, kl
