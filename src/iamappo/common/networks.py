"""Small policy and value networks shared by every stage."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

from iamappo.common.config import is_int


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


INPUTS = ("raw", "relative")
"""What a network computes on before its running normalisation: ``raw``, the observation as the
environment gives it (the paper's); ``relative``, the other positions seen from the agent's own
(actor, :func:`relative_obs`) or the agents' from their centre (critic, :func:`centred_state`),
with the agent's own position and the centre kept as they are. Both are functions of the same
input."""

OWN_DIM, SLOT_DIM = 6, 4
"""The observation layout these networks read (``iamappo.env.core``'s, checked by the tests):
``[p_i, v_i, p_e]`` then slots ``(p_j, v_j)``, an empty slot all zeros."""


def relative_obs(obs: torch.Tensor, id_dim: int = 0) -> torch.Tensor:
    """``obs [..., 6 + 4 S + id_dim]`` with ``p_e`` and every filled slot's ``p_j`` replaced by
    their offset from ``p_i``: ``[p_i, v_i, p_e - p_i, (p_j - p_i, v_j), ..., id]``. Empty slots
    stay zero; the last ``id_dim`` floats (the agent's identity, ``FMAConfig.id_dim``) pass
    through."""
    body, ident = obs[..., : obs.shape[-1] - id_dim], obs[..., obs.shape[-1] - id_dim :]
    own, slots = body[..., :OWN_DIM], body[..., OWN_DIM:].unflatten(-1, (-1, SLOT_DIM))
    p_i = own[..., None, 0:2]  # [..., 1, 2]
    filled = slots.ne(0).any(-1, keepdim=True)
    offsets = torch.where(filled, slots[..., 0:2] - p_i, 0.0)
    slots = torch.cat([offsets, slots[..., 2:]], -1).flatten(-2)
    return torch.cat([own[..., 0:4], own[..., 4:6] - own[..., 0:2], slots, ident], -1)


def centred_state(state: torch.Tensor, extra_dim: int = 0) -> torch.Tensor:
    """``s [..., 4 N + 4 + extra_dim] = [(p_i, v_i) ..., p_e, v_e, extra]`` as ``[c, (p_i - c,
    v_i) ..., p_e - c, v_e, extra]`` ``[..., 4 N + 6 + extra_dim]``, with ``c`` the agents' mean
    position (the area's edge and the pursuer are seen from the swarm, the formation from its
    centre); the last ``extra_dim`` floats (the agents' patterns, ``MAPPOConfig.critic_pattern``)
    pass through."""
    body, extra = (
        state[..., : state.shape[-1] - extra_dim],
        state[..., state.shape[-1] - extra_dim :],
    )
    agents = body[..., :-4].unflatten(-1, (-1, 4))  # [..., N, 4]
    centre = agents[..., 0:2].mean(-2)  # [..., 2]
    moved = torch.cat([agents[..., 0:2] - centre.unsqueeze(-2), agents[..., 2:]], -1)
    pursuer = [body[..., -4:-2] - centre, body[..., -2:]]
    return torch.cat([centre, moved.flatten(-2), *pursuer, extra], -1)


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


def gaussian_kl(
    mean0: torch.Tensor, log_std0: torch.Tensor, mean1: torch.Tensor, log_std1: torch.Tensor
) -> torch.Tensor:
    """KL(N(mean0, std0^2) || N(mean1, std1^2)) of diagonal Gaussians, summed over the last
    (action) dim (torch's closed form, per dim)."""
    p = torch.distributions.Normal(mean0, log_std0.exp())
    q = torch.distributions.Normal(mean1, log_std1.exp())
    return torch.distributions.kl_divergence(p, q).sum(-1)


class GaussianActor(nn.Module):
    """pi(a | o): a diagonal Gaussian over the 2-D acceleration with a learned, state-free std.

    ``forward(obs [..., obs_dim]) -> mean [..., act_dim]`` on raw observations, made relative
    first if ``inputs="relative"`` (:data:`INPUTS`), normalised by the running statistics
    ``obs_norm`` (updated by the trainer between iterations, frozen within one). Actions are
    sampled unclipped (the env clips them); log-probabilities are of the unclipped sample.
    ``id_dim``: the observation's last floats that are the agent's identity, not positions
    (``FMAConfig.id_dim``). ``own_id`` = N > 0: the actor itself appends to its normalised input
    the one-hot of each agent's index over the agent axis (the second-to-last of ``obs``, of
    size N), so that agents in one place can act differently with h'_i unchanged
    (``MAPPOConfig.actor_id``; :func:`with_own_identity` adds it to a trained actor).
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int],
        init_log_std: float,
        inputs: str = "raw",
        id_dim: int = 0,
        own_id: int = 0,
    ) -> None:
        super().__init__()
        check_inputs(inputs)
        if not 0 <= id_dim < obs_dim:
            raise ValueError(f"id_dim={id_dim}: must be >= 0 and below obs_dim={obs_dim}")
        if not is_int(own_id) or own_id < 0:
            raise ValueError(f"own_id={own_id!r}: must be an int >= 0 (0: no own identity)")
        self.inputs, self.id_dim, self.own_id = inputs, id_dim, own_id
        self.obs_norm = RunningMeanStd((obs_dim,))
        self.mean = MLP(obs_dim + own_id, hidden, act_dim, out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """What ``obs_norm`` sees: ``obs`` itself, or :func:`relative_obs` of it."""
        return relative_obs(obs, self.id_dim) if self.inputs == "relative" else obs

    def prepare(self, obs: torch.Tensor) -> torch.Tensor:
        """What the first layer reads: the normalised :meth:`features` of ``obs``, then the
        agents' one-hot (``own_id``). It has no weights, so a trainer computes it once for
        the minibatches of one iteration (``obs_norm`` is frozen within one)."""
        x = self.obs_norm.normalize(self.features(obs))
        if self.own_id:
            if obs.dim() < 2 or obs.shape[-2] != self.own_id:
                raise ValueError(
                    f"obs {tuple(obs.shape)}: an actor with own_id={self.own_id} needs the "
                    f"agent axis, of size {self.own_id}, second to last"
                )
            eye = torch.eye(self.own_id, dtype=x.dtype, device=x.device)
            x = torch.cat([x, eye.expand(*x.shape[:-1], self.own_id)], dim=-1)
        return x

    def head(self, x: torch.Tensor) -> torch.Tensor:
        """The mean action of a :meth:`prepare`-d input."""
        return self.mean(x)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.prepare(obs))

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
        """What rebuilds the network (JSON-able): ``{"obs_dim", "act_dim", "hidden_sizes",
        "inputs", "id_dim"}``, and ``"own_id"`` where it is not 0 (so the records of actors
        without it read as before).

        The std's initial value is not part of it: the learned ``log_std`` is in the state.
        """
        linears = [m for m in self.mean.net if isinstance(m, nn.Linear)]
        spec = {
            "obs_dim": linears[0].in_features - self.own_id,
            "act_dim": linears[-1].out_features,
            "hidden_sizes": [m.out_features for m in linears[:-1]],
            "inputs": self.inputs,
            "id_dim": self.id_dim,
        }
        return spec | ({"own_id": self.own_id} if self.own_id else {})

    @classmethod
    def from_spec(
        cls, spec: Mapping[str, Any], state: Mapping[str, torch.Tensor] | None = None
    ) -> GaussianActor:
        """The actor :meth:`spec` describes, with ``state`` (a state dict) loaded if given.

        A spec without ``inputs``, ``id_dim`` or ``own_id`` (written before they existed) is
        ``raw`` with no identity. Raises ValueError if ``spec`` is malformed or ``state`` does
        not fit the network.
        """
        check_spec(spec, ints=("obs_dim", "act_dim"), lists=("hidden_sizes",))
        inputs, id_dim = spec.get("inputs", "raw"), spec.get("id_dim", 0)
        own_id = spec.get("own_id", 0)
        if not is_int(own_id) or own_id < 0:
            raise ValueError(f"network {dict(spec)}: own_id={own_id!r} must be an int >= 0")
        if inputs not in INPUTS:
            raise ValueError(f"network {dict(spec)}: inputs={inputs!r} is not one of {INPUTS}")
        if not is_int(id_dim) or not 0 <= id_dim < spec["obs_dim"]:
            raise ValueError(
                f"network {dict(spec)}: id_dim={id_dim!r} must be an int from 0 to obs_dim - 1"
            )
        actor = cls(
            spec["obs_dim"],
            spec["act_dim"],
            spec["hidden_sizes"],
            init_log_std=0.0,
            inputs=inputs,
            id_dim=id_dim,
            own_id=own_id,
        )
        if state is not None:
            load_state(actor, state, spec)
        return actor


def with_own_identity(actor: GaussianActor, num_agents: int) -> GaussianActor:
    """A copy of ``actor`` (with no own identity) that appends each agent's one-hot over
    ``num_agents`` agents to its input (``own_id``), the new first-layer weights at zero: it
    acts exactly as ``actor`` until they are trained."""
    if actor.own_id:
        raise ValueError(f"the actor already has own_id={actor.own_id}")
    spec = actor.spec()
    widened = GaussianActor.from_spec(spec | {"own_id": num_agents})
    state = {k: v.clone() for k, v in actor.state_dict().items()}
    first = "mean.net.0.weight"
    weight = state[first]
    state[first] = torch.cat([weight, weight.new_zeros(weight.shape[0], num_agents)], dim=1)
    load_state(widened, state, widened.spec())
    return widened.to(weight.device)


class Critic(nn.Module):
    """V(s): ``forward(state [..., state_dim]) -> value [...]`` (or ``[..., heads]`` with
    ``heads > 1``: one value per agent) in normalised value units, on raw states (or, with
    ``inputs="relative"``, :func:`centred_state` of them) normalised by the running statistics
    ``state_norm``. The last ``extra_dim`` floats of the state are not positions (the agents'
    patterns, ``MAPPOConfig.critic_pattern``): they pass the transform untouched."""

    def __init__(
        self,
        state_dim: int,
        hidden: Sequence[int],
        heads: int = 1,
        inputs: str = "raw",
        extra_dim: int = 0,
    ) -> None:
        super().__init__()
        check_inputs(inputs)
        if not 0 <= extra_dim < state_dim:
            raise ValueError(f"extra_dim={extra_dim}: must be >= 0 and below state_dim={state_dim}")
        self.heads, self.inputs, self.extra_dim = heads, inputs, extra_dim
        width = state_dim + 2 if inputs == "relative" else state_dim
        self.state_norm = RunningMeanStd((width,))
        self.value = MLP(width, hidden, heads, out_gain=1.0)

    def features(self, state: torch.Tensor) -> torch.Tensor:
        """What ``state_norm`` sees: ``state`` itself, or :func:`centred_state` of it."""
        return centred_state(state, self.extra_dim) if self.inputs == "relative" else state

    def prepare(self, state: torch.Tensor) -> torch.Tensor:
        """What the first layer reads: the normalised :meth:`features` of ``state`` (no
        weights: see :meth:`GaussianActor.prepare`)."""
        return self.state_norm.normalize(self.features(state))

    def head(self, x: torch.Tensor) -> torch.Tensor:
        """The value of a :meth:`prepare`-d input."""
        value = self.value(x)
        return value.squeeze(-1) if self.heads == 1 else value

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.head(self.prepare(state))


def check_inputs(inputs: str) -> None:
    """ValueError unless ``inputs`` is one of :data:`INPUTS`."""
    if inputs not in INPUTS:
        raise ValueError(f"inputs={inputs!r}: expected one of {INPUTS}")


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
