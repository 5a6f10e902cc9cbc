"""Small policy and value networks shared by every stage."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn


class RunningMeanStd(nn.Module):
    """Running mean and variance (float64 buffers) of a stream of ``[..., *shape]`` batches.

    Used per feature for observations and states (positions stay raw metres in the environment,
    as in the paper; this is the networks' normalisation) and as a scalar for value targets.
    """

    def __init__(self, shape: tuple[int, ...] = (), clip: float = 10.0) -> None:
        super().__init__()
        self.clip = clip
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.full((), 1e-4, dtype=torch.float64))

    def update(self, x: torch.Tensor) -> None:
        """Fold in a batch whose trailing dims are ``shape`` (Chan et al.'s parallel update)."""
        x = x.detach().to(torch.float64).reshape(-1, *self.mean.shape)
        batch_mean, batch_var, n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + n
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.mean += delta * n / total
        self.var = m2 / total
        self.count = total

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        z = (x - self.mean) / self.var.sqrt().clamp_min(1e-6)
        return z.clamp(-self.clip, self.clip).to(x.dtype)

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x * self.var.sqrt().clamp_min(1e-6) + self.mean).to(x.dtype)


class MLP(nn.Module):
    """``Linear -> Tanh`` per hidden layer, then a linear head (orthogonal init)."""

    def __init__(self, in_dim: int, hidden: Sequence[int], out_dim: int, out_gain: float) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = in_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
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

    ``forward(obs [..., obs_dim]) -> mean [..., act_dim]`` on raw observations, normalised by the
    running statistics ``obs_norm`` (updated by the trainer between iterations, frozen within
    one). Actions are sampled unclipped (the env clips them); log-probabilities are of the
    unclipped sample.
    """

    def __init__(
        self, obs_dim: int, act_dim: int, hidden: Sequence[int], init_log_std: float
    ) -> None:
        super().__init__()
        self.obs_norm = RunningMeanStd((obs_dim,))
        self.mean = MLP(obs_dim, hidden, act_dim, out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.mean(self.obs_norm.normalize(obs))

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

    def spec(self) -> dict[str, Any]:
        """What rebuilds the network (JSON-able): ``{"obs_dim", "act_dim", "hidden_sizes"}``.

        The std's initial value is not part of it: the learned ``log_std`` is in the state.
        """
        linears = [m for m in self.mean.net if isinstance(m, nn.Linear)]
        return {
            "obs_dim": linears[0].in_features,
            "act_dim": linears[-1].out_features,
            "hidden_sizes": [m.out_features for m in linears[:-1]],
        }

    @classmethod
    def from_spec(
        cls, spec: Mapping[str, Any], state: Mapping[str, torch.Tensor] | None = None
    ) -> GaussianActor:
        """The actor :meth:`spec` describes, with ``state`` (a state dict) loaded if given.

        Raises ValueError if ``spec`` is malformed or ``state`` does not fit the network.
        """
        check_spec(spec, ints=("obs_dim", "act_dim"), lists=("hidden_sizes",))
        actor = cls(spec["obs_dim"], spec["act_dim"], spec["hidden_sizes"], init_log_std=0.0)
        if state is not None:
            load_state(actor, state, spec)
        return actor


class Critic(nn.Module):
    """V(s): ``forward(state [..., state_dim]) -> value [...]`` (or ``[..., heads]`` with
    ``heads > 1``: one value per agent) in normalised value units, on raw states normalised by
    the running statistics ``state_norm``."""

    def __init__(self, state_dim: int, hidden: Sequence[int], heads: int = 1) -> None:
        super().__init__()
        self.heads = heads
        self.state_norm = RunningMeanStd((state_dim,))
        self.value = MLP(state_dim, hidden, heads, out_gain=1.0)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        value = self.value(self.state_norm.normalize(state))
        return value.squeeze(-1) if self.heads == 1 else value


def check_spec(spec: Mapping[str, Any], ints: Sequence[str], lists: Sequence[str] = ()) -> None:
    """Raise ValueError unless every ``ints`` entry of a network spec is an int >= 1 and every
    ``lists`` entry a list of them."""

    def positive(x: Any) -> bool:
        return isinstance(x, int) and not isinstance(x, bool) and x >= 1

    bad = [k for k in ints if not positive(spec.get(k))]
    bad += [
        k
        for k in lists
        if not isinstance(spec.get(k), (list, tuple)) or not all(positive(h) for h in spec[k])
    ]
    if bad:
        raise ValueError(
            f"network {dict(spec)} is malformed: {bad} must be ints >= 1 (lists of them for "
            f"{list(lists)})"
        )


def load_state(module: nn.Module, state: Mapping[str, torch.Tensor], spec: Mapping) -> None:
    """``module.load_state_dict(state)`` (strict), or ValueError saying it does not fit ``spec``."""
    try:
        module.load_state_dict(state)
    except RuntimeError as err:
        raise ValueError(f"the weights do not fit the network {dict(spec)} ({err})") from err
