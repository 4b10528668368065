"""Networks of the playbook's embedding model and of its information-bottleneck objective (sec 3.1, 3.3).

* :class:`StateActionEmbedding` (theta, with the action encoder psi): s_t and a_{t:t+H} are encoded separately,
  the action sequence into a Gaussian action latent z^a (p_psi(z^a | a_{t:t+H})), and both are projected to the
  raw play weights w in R^M.
* :class:`LatentMapping` (xi): p_xi(z^{s_{t+H}} | s_t, z^a), a diagonal Gaussian.
* :class:`StateVAE`: a beta-VAE on states whose encoder gives the state latent z^s.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


def mlp(in_features: int, out_features: int, hidden: int, depth: int = 2) -> nn.Sequential:
    layers, d = [], in_features
    for _ in range(depth):
        layers += [nn.Linear(d, hidden), nn.SiLU()]
        d = hidden
    layers.append(nn.Linear(d, out_features))
    return nn.Sequential(*layers)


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


class StateActionEmbedding(nn.Module):
    """(s_t, a_{t:t+H}) -> raw play weights w [..., M], with the action latent it went through."""

    def __init__(self, obs_dim: int, action_dim: int, horizon: int, num_primitives: int, action_latent_dim: int,
                 hidden: int = 256):
        super().__init__()
        self.horizon = horizon
        self.state_encoder = nn.Sequential(mlp(obs_dim, hidden, hidden, 1), nn.SiLU())
        self.action_encoder = GaussianMLP(horizon * action_dim, action_latent_dim, hidden)  # psi
        self.projection = mlp(hidden + action_latent_dim, num_primitives, hidden, 1)

    def forward(self, observation: torch.Tensor, action: torch.Tensor):
        """observation [..., D], action [..., H, A] -> (w, z^a, z^a loc, z^a scale).

        z^a is a reparameterized sample in training mode and the mean in eval mode (conversion, acting).
        """
        z_loc, z_scale = self.action_encoder(action.flatten(-2))
        z = z_loc + z_scale * torch.randn_like(z_loc) if self.training else z_loc
        w = torch.sigmoid(self.projection(torch.cat([self.state_encoder(observation), z], -1)))  # in the plays' range
        return w, z, z_loc, z_scale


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
