"""Small policy and value networks shared by every stage."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn


class MLP(nn.Module):
    """LayerNorm on the raw input, then ``Linear -> LayerNorm -> Tanh`` per hidden layer.

    The input LayerNorm is the whole of our observation normalisation: positions stay raw (metres)
    in the environment, as in the paper (MAPPO's ``use_feature_normalization`` habit).
    """

    def __init__(self, in_dim: int, hidden: Sequence[int], out_dim: int, out_gain: float) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.LayerNorm(in_dim)]
        width = in_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.LayerNorm(h), nn.Tanh()]
            width = h
        head = nn.Linear(width, out_dim)
        layers.append(head)
        self.net = nn.Sequential(*layers)
        for m in self.net:
            if isinstance(m, nn.Linear):
                nn.init.orthogonal_(m.weight, gain=out_gain if m is head else 2**0.5)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class GaussianActor(nn.Module):
    """pi(a | o): a diagonal Gaussian over the 2-D acceleration with a learned, state-free std.

    ``forward(obs [..., obs_dim]) -> mean [..., act_dim]``; actions are sampled unclipped (the env
    clips them), and log-probabilities are of the unclipped sample.
    """

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: Sequence[int], init_log_std: float
    ) -> None:
        super().__init__()
        self.mean = MLP(obs_dim, hidden, act_dim, out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mean(obs)

    def sample(
        self, obs: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(action, log_prob) with noise from ``generator`` (so runs are reproducible)."""
        mean = self(obs)
        noise = torch.randn(mean.shape, generator=generator, device=mean.device)
        action = mean + self.log_std.exp() * noise
        return action, self.log_prob(mean, action)

    def log_prob(self, mean: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Log-density ``[...]`` of ``action`` under N(mean, std^2), summed over action dims."""
        return torch.distributions.Normal(mean, self.log_std.exp()).log_prob(action).sum(-1)

    def entropy(self) -> torch.Tensor:
        """Entropy of the (state-free) Gaussian, a scalar."""
        return torch.distributions.Normal(0.0, self.log_std.exp()).entropy().sum()


class Critic(nn.Module):
    """V(s): ``forward(state [..., state_dim]) -> value [...]`` (in normalised units)."""

    def __init__(self, state_dim: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.value = MLP(state_dim, hidden, 1, out_gain=1.0)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.value(state).squeeze(-1)
