"""Division control: the rules that give each agent its formation pattern c# every step.

A division rule is a :class:`DivisionRule`: ``rule(env) -> pattern [B, N]`` over an
:class:`FMAEnv`'s current state, and ``rule.cost(env) -> comm.Bits`` with the up- and down-link
bits ``[B]`` that the decision of this step costs (paper section II-B). The rules:

- :data:`central_rule`, pi_f* (CE): a controller that knows every position;
- :class:`LeaderFollowerRule`, pi_f*' (LF): agent 0 runs the central rule on what it hears;
- :data:`random_rule` (RAN) and :func:`fixed_rule`;
- :class:`LearnedRule`, pi_f (IL/IA): each agent's :class:`DivisionPolicy` gives a confidence
  z_i, broadcast to its neighbours, aggregated (:func:`aggregate_confidence`) and argmaxed;
- :class:`LocalRule`: the same communication, with z_i the central rule at agent i's own
  estimate of beta (no network), the baseline of pi_f.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from iamappo.common.networks import (
    INPUTS,
    MLP,
    RunningMeanStd,
    check_inputs,
    check_spec,
    load_state,
    relative_obs,
)
from iamappo.env.core import OWN_DIM, OWN_P, OWN_PE, SLOT_DIM, FMAState, Tables, off_diagonal
from iamappo.hierarchy import comm

if TYPE_CHECKING:
    from iamappo.env.fma import FMAEnv


PAPER_SIZES = comm.MessageSizes()
"""[Omega_pi, Omega_pe, Omega_z, Omega_s] = [64, 64, 1, 3] bits, the paper's message sizes."""


class DivisionRule(abc.ABC):
    """Who decides c#: ``rule(env) -> pattern [B, N]`` (long, formation sizes) for this step.

    ``cost(env)`` gives the bits ``[B]`` (float64) that this step's decision communicates, with
    the message sizes ``sizes``; call it on the same env state as the decision.
    """

    def __init__(self, sizes: comm.MessageSizes = PAPER_SIZES) -> None:
        self.sizes = sizes

    @abc.abstractmethod
    def __call__(self, env: FMAEnv) -> torch.Tensor: ...

    @abc.abstractmethod
    def cost(self, env: FMAEnv) -> comm.Bits: ...


def _per_env(env: FMAEnv, bits: comm.Bits) -> comm.Bits:
    """A constant per-step cost as ``[B]`` float64 tensors."""

    def full(x: float) -> torch.Tensor:
        return torch.full((env.num_envs,), float(x), dtype=torch.float64, device=env.device)

    return comm.Bits(up=full(bits.up), down=full(bits.down))


# ---- the central rule pi_f* ----
def central_confidence(tables: Tables, state: FMAState) -> torch.Tensor:
    """One-hot instruction z_i ``[B, N, K]`` of the central rule, eq. (central control).

    z_i^c = 1 iff delta_min^c <= beta_i < delta_max^c, with beta_i the distance (m) from the
    centre of agent i's current group (under ``state.pattern``) to the adversary.
    """
    beta = torch.linalg.vector_norm(
        tables.group_centre(state.p, state.pattern) - state.p_e.unsqueeze(-2), dim=-1
    )
    return instruction_from_beta(tables, beta)


def instruction_from_beta(tables: Tables, beta: torch.Tensor) -> torch.Tensor:
    """One-hot ``[..., K]``: z^c = 1 iff delta_min^c <= beta < delta_max^c, for ``beta [...]``."""
    beta = beta.unsqueeze(-1)
    return ((tables.interval_lo <= beta) & (beta < tables.interval_hi)).float()


def pattern_from_confidence(tables: Tables, confidence: torch.Tensor) -> torch.Tensor:
    """Formation size ``[B, N]`` of the highest confidence ``[B, N, K]`` (ties: first)."""
    return tables.formations[confidence.argmax(dim=-1)]


class CentralRule(DivisionRule):
    """pi_f* (CE-MAPPO): a central controller applies eq. (central control) to the true state.

    Cost per step: up N*Omega_pi + Omega_pe (every position and the adversary's), down N*Omega_z.
    """

    def __call__(self, env: FMAEnv) -> torch.Tensor:
        return pattern_from_confidence(env.tables, central_confidence(env.tables, env.state))

    def cost(self, env: FMAEnv) -> comm.Bits:
        return _per_env(env, comm.centralized(env.config.num_agents, self.sizes))


central_rule = CentralRule()
"""pi_f*: the central rule on the true state."""


class HysteresisRule(CentralRule):
    """A labelled variant of pi_f* that does not chatter (not the paper's rule).

    The paper's rule measures beta_i from agent i's current group, so right after a split the
    F4 group farther from the pursuer is often past the threshold, picks F8, rejoins a swarm
    whose centre is near the pursuer, and splits again. Here a move to a coarser formation c
    is judged on the group it would make: agent i takes c only if the centre of its group
    under c (every agent in c) is at least ``delta_min^c + margin`` from the pursuer, and
    otherwise keeps its current pattern. A move to a finer formation is the paper's. The
    central controller knows every position: the cost is pi_f*'s (inherited).
    """

    def __init__(self, margin: float = 0.0, sizes: comm.MessageSizes = PAPER_SIZES) -> None:
        if not isinstance(margin, (int, float)) or isinstance(margin, bool) or margin < 0:
            raise ValueError(f"margin={margin!r}: must be a distance >= 0 (m)")
        super().__init__(sizes)
        self.margin = float(margin)

    def __call__(self, env: FMAEnv) -> torch.Tensor:
        tables, state = env.tables, env.state
        chosen = super().__call__(env)
        coarser = chosen > state.pattern
        k = tables.pattern_index(chosen)
        beta = torch.linalg.vector_norm(
            tables.group_centre(state.p, chosen) - state.p_e.unsqueeze(-2), dim=-1
        )
        clear = beta >= tables.interval_lo[k] + self.margin
        return torch.where(coarser & ~clear, state.pattern, chosen)


# ---- the leader-follower rule pi_f*' ----
class LeaderFollowerRule(DivisionRule):
    """pi_f*' (LF-MAPPO): agent ``leader`` runs the central rule and instructs its followers.

    What the leader knows, per env:
      - the adversary's position p_e: sensed by itself (every o_i holds p_e), exact;
      - its own position, exact; a follower's position: the last one it heard. A follower is
        heard in a step iff it is within delta_com of the leader (``env.obs.neighbours``), no
        relaying; in an env whose step counter is 0 (a fresh episode, and on the rule's first
        call for an env) the leader knows every position (the swarm reports once at deployment);
      - every agent's current pattern: links are symmetric, so the leader knows which followers
        received its last instructions and which kept their pattern, i.e. ``state.pattern``.
    The leader computes z_i of eq. (central control) for every agent from these positions;
    a follower beyond delta_com receives no instruction and keeps its previous pattern.
    With every follower in range it equals :data:`central_rule` exactly.

    The rule keeps the last-heard positions between calls: use one rule object per env.
    Cost per step (paper): up (N-1)*Omega_pi, down (N-1)*Omega_z, booked whether or not a
    message arrives.
    """

    def __init__(self, leader: int = 0, sizes: comm.MessageSizes = PAPER_SIZES) -> None:
        if isinstance(leader, bool) or not isinstance(leader, int) or leader < 0:
            raise ValueError(f"leader={leader!r}: must be an agent index >= 0")
        super().__init__(sizes)
        self.leader = leader
        self.known_p: torch.Tensor | None = None  # [B, N, 2] positions as the leader last heard

    def __call__(self, env: FMAEnv) -> torch.Tensor:
        state, n = env.state, env.config.num_agents
        if self.leader >= n:
            raise ValueError(f"leader={self.leader}: must be an agent index < N={n}")
        heard = env.obs.neighbours[:, self.leader].clone()  # [B, N] within delta_com of leader
        heard[:, self.leader] = True
        if self.known_p is None or self.known_p.shape != state.p.shape:
            self.known_p = state.p.clone()
        fresh = (state.t == 0).view(-1, 1)
        self.known_p = torch.where((heard | fresh).unsqueeze(-1), state.p, self.known_p)
        believed = dataclasses.replace(state, p=self.known_p)
        instruction = pattern_from_confidence(env.tables, central_confidence(env.tables, believed))
        return torch.where(heard, instruction, state.pattern)

    def cost(self, env: FMAEnv) -> comm.Bits:
        return _per_env(env, comm.leader_follower(env.config.num_agents, self.sizes))


# ---- rules without learning ----
class FixedRule(DivisionRule):
    """Every agent holds formation ``size`` every step; nothing is communicated."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.size = size

    def __call__(self, env: FMAEnv) -> torch.Tensor:
        env.config.formation_index(self.size)  # raises a ConfigError naming C if not in it
        return torch.full_like(env.state.pattern, self.size)

    def cost(self, env: FMAEnv) -> comm.Bits:
        return _per_env(env, comm.Bits(0.0, 0.0))


def fixed_rule(size: int) -> DivisionRule:
    """Every agent holds formation ``size`` every step."""
    return FixedRule(size)


class RandomRule(DivisionRule):
    """RAN: each agent draws its pattern uniformly from C every step (env's generator).

    Cost: the paper books RAN-MAPPO with CE-MAPPO's cost (Table III row "CE/RAN-MAPPO"): the
    instructions come from the central controller, which still gathers every position.
    """

    def __call__(self, env: FMAEnv) -> torch.Tensor:
        k = torch.randint(
            env.config.num_formations,
            env.state.pattern.shape,
            generator=env.generator,
            device=env.device,
        )
        return env.tables.formations[k]

    def cost(self, env: FMAEnv) -> comm.Bits:
        return _per_env(env, comm.centralized(env.config.num_agents, self.sizes))


random_rule = RandomRule()
"""RAN: each agent draws its pattern uniformly from C every step."""


class FunctionRule(DivisionRule):
    """A plain callable ``env -> pattern [B, N]`` as a rule; its cost is unknown (NaN bits)."""

    def __init__(self, fn: Callable[[FMAEnv], torch.Tensor]) -> None:
        super().__init__()
        self.fn = fn

    def __call__(self, env: FMAEnv) -> torch.Tensor:
        return self.fn(env)

    def cost(self, env: FMAEnv) -> comm.Bits:
        return _per_env(env, comm.Bits(math.nan, math.nan))


# ---- the decentralised rule pi_f ----
FEATURE_SETS = ("o", "o+rule")
"""pi_f's input sets: ``"o"`` (the default) is o_i, its slot mask and the current pattern (the
paper's h_i = o_i); ``"o+rule"`` (a labelled variant) adds K + 2 numbers computed from those:
the central rule applied to what agent i hears (see :func:`local_beta`)."""


def _check_features(features: str) -> None:
    if features not in FEATURE_SETS:
        raise ValueError(f"features must be one of {FEATURE_SETS}, got {features!r}")


def local_beta(env: FMAEnv) -> torch.Tensor:
    """``[B, N, 2]``: agent i's own estimate of the central rule's beta_i, from o_i alone.

    Column 0 is the distance (m) from the centre of the members of i's current group that i hears
    (itself included) to the pursuer; column 1 is the share of its group that it hears. Both come
    from ``obs.local`` (own position, sensed pursuer, neighbours' positions), its slot mask and the
    fixed teammate matrix, so no message is added. When i hears its whole group the estimate is
    beta_i (up to float rounding).
    """
    return beta_estimate(env.tables, env.obs.local, env.obs.local_mask, env.state.pattern)


def beta_estimate(
    tables: Tables, local: torch.Tensor, local_mask: torch.Tensor, pattern: torch.Tensor
) -> torch.Tensor:
    """:func:`local_beta` ``[B, N, 2]`` from o_i ``local [B, N, OWN_DIM + SLOT_DIM (N - 1)]``,
    its slot mask ``[B, N, N - 1]`` (bool) and the pattern each agent holds ``[B, N]``."""
    n = pattern.shape[-1]
    rows = torch.arange(n, device=local.device)
    member = tables.team_weights[tables.pattern_index(pattern), rows] > 0  # [B, N, N]
    heard = off_diagonal(member) & local_mask  # [B, N, N-1]
    slots = local[..., OWN_DIM:].unflatten(-1, (n - 1, SLOT_DIM))[..., OWN_P]  # p_j
    dtype = local.dtype
    count = 1 + heard.sum(-1, keepdim=True).to(dtype)
    centre = (local[..., OWN_P] + (slots * heard.unsqueeze(-1).to(dtype)).sum(-2)) / count
    beta = torch.linalg.vector_norm(centre - local[..., OWN_PE], dim=-1, keepdim=True)
    return torch.cat([beta, count / member.sum(-1, keepdim=True).to(dtype)], dim=-1)


def _o_dim(others: int) -> int:
    """Width of o_i (``obs.local``) with ``others`` = N - 1 slots: own info, then (p_j, v_j)."""
    return OWN_DIM + SLOT_DIM * others


def local_confidence(tables: Tables, h: torch.Tensor) -> torch.Tensor:
    """:class:`LocalRule`'s hat z ``[..., N, K]`` from stored inputs h_i ``[..., N, F]`` of
    :func:`division_features` (either set): the central rule's instruction at agent i's own
    estimate of beta_i, computed from the o_i, slot mask and pattern that h_i begins with."""
    *lead, n, f = h.shape
    flat = h.reshape(-1, n, f)
    o_dim, k = _o_dim(n - 1), tables.formations.numel()
    local, mask = flat[..., :o_dim], flat[..., o_dim : o_dim + n - 1] > 0.5
    pattern = tables.formations[flat[..., o_dim + n - 1 : o_dim + n - 1 + k].argmax(-1)]
    beta = beta_estimate(tables, local, mask, pattern)[..., 0]
    return instruction_from_beta(tables, beta).reshape(*lead, n, k)


def division_features(env: FMAEnv, features: str = "o") -> torch.Tensor:
    """pi_f's input h_i ``[B, N, division_feature_dim(N, K, features)]`` for the env's state.

    ``"o"``: o_i (``obs.local``), its slot mask as 0/1, and a one-hot of the pattern agent i holds
    now. The mask tells a neighbour at zero from an empty slot; the pattern is agent i's own: the
    central rule it imitates measures beta_i from the centre of i's *current* group.
    ``"o+rule"``: the same, then :func:`local_beta` (the estimate of beta_i and the share of the
    group heard), then the one-hot instruction of the central rule at that estimate. The MLP
    learns when to trust it: it is exact when agent i hears its whole group.
    """
    _check_features(features)
    obs = env.obs
    current = torch.nn.functional.one_hot(
        env.tables.pattern_index(env.state.pattern), env.config.num_formations
    )
    dtype = obs.local.dtype
    parts = [obs.local, obs.local_mask.to(dtype), current.to(dtype)]
    if features == "o+rule":
        estimate = local_beta(env)
        parts += [estimate, instruction_from_beta(env.tables, estimate[..., 0])]
    return torch.cat(parts, dim=-1)


def division_feature_dim(num_agents: int, num_formations: int, features: str = "o") -> int:
    """Width of :func:`division_features` for N agents, K formations and a feature set: o_i,
    one mask entry per other agent, the pattern's one-hot, and for ``"o+rule"`` the estimate
    (beta_i, share heard) and its one-hot instruction."""
    _check_features(features)
    extra = num_formations + 2 if features == "o+rule" else 0
    return _o_dim(num_agents - 1) + (num_agents - 1) + num_formations + extra


def aggregate_confidence(z: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """phi_i^c = sum of z_j^c over j in {i} U xi_i (information aggregation), ``[..., N, K]``.

    Args:
        z: ``[..., N, K]`` confidences hat z_j broadcast by every agent.
        neighbours: ``[..., N, N]`` bool, row i marks xi_i (the diagonal is ignored: i counts
            once).
    """
    n = neighbours.shape[-1]
    heard = neighbours | torch.eye(n, dtype=torch.bool, device=neighbours.device)
    return heard.to(z.dtype) @ z


class DivisionPolicy(nn.Module):
    """pi_f: ``forward(h [..., in_dim]) -> hat z [..., K]``, one confidence per formation.

    An MLP on h_i (:func:`division_features` of the set ``features``), shared by all agents, with
    the inputs normalised by running statistics ``obs_norm`` (fitted by the imitation stage).
    With ``inputs="relative"`` the o_i part of h_i is first made relative to p_i
    (:func:`~iamappo.common.networks.relative_obs`), a fixed function of o_i.
    Trained by imitation to regress the central rule's one-hot instruction, so outputs are
    unbounded reals near {0, 1}.
    """

    def __init__(
        self,
        in_dim: int,
        num_formations: int,
        hidden: Sequence[int],
        features: str = "o",
        inputs: str = "raw",
    ) -> None:
        super().__init__()
        _check_features(features)
        check_inputs(inputs)
        self.in_dim, self.num_formations, self.hidden = in_dim, num_formations, tuple(hidden)
        self.features, self.inputs = features, inputs
        extra = num_formations + 2 if features == "o+rule" else 0
        others, left = divmod(in_dim - OWN_DIM - num_formations - extra, SLOT_DIM + 1)  # N - 1
        if inputs == "relative" and (left or others < 0):  # it must find o_i in h_i
            raise ValueError(
                f"in_dim={in_dim} is not the width of h_i for features={features!r} and "
                f"{num_formations} formations (see division_feature_dim)"
            )
        self.o_dim = _o_dim(others)
        self.obs_norm = RunningMeanStd((in_dim,))
        self.net = MLP(in_dim, hidden, num_formations, out_gain=0.01)

    def features_of(self, h: torch.Tensor) -> torch.Tensor:
        """What ``obs_norm`` sees: ``h``, or ``h`` with its o_i part made relative."""
        if self.inputs == "raw":
            return h
        return torch.cat([relative_obs(h[..., : self.o_dim]), h[..., self.o_dim :]], -1)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(self.obs_norm.normalize(self.features_of(h)))

    def spec(self) -> dict[str, Any]:
        """What rebuilds the network (JSON-able): ``{"in_dim", "num_formations",
        "hidden_sizes", "features", "inputs"}``."""
        return {
            "in_dim": self.in_dim,
            "num_formations": self.num_formations,
            "hidden_sizes": list(self.hidden),
            "features": self.features,
            "inputs": self.inputs,
        }

    @classmethod
    def from_spec(
        cls, spec: Mapping[str, Any], state: Mapping[str, torch.Tensor] | None = None
    ) -> DivisionPolicy:
        """The pi_f :meth:`spec` describes, with ``state`` (a state dict) loaded if given.

        Raises ValueError if ``spec`` is malformed, names no feature set of
        :data:`FEATURE_SETS`, or ``state`` does not fit the network.
        """
        if spec.get("features") not in FEATURE_SETS:
            raise ValueError(
                f"network {dict(spec)} records no input feature set of {FEATURE_SETS} "
                f"(features={spec.get('features')!r})"
            )
        check_spec(spec, ints=("in_dim", "num_formations"), lists=("hidden_sizes",))
        inputs = spec.get("inputs", "raw")  # records written before it existed are raw
        if inputs not in INPUTS:
            raise ValueError(f"network {dict(spec)}: inputs={inputs!r} is not one of {INPUTS}")
        pi_f = cls(
            spec["in_dim"], spec["num_formations"], spec["hidden_sizes"], spec["features"], inputs
        )
        if state is not None:
            load_state(pi_f, state, spec)
        return pi_f


class ConfidenceRule(DivisionRule):
    """A decentralised rule: every agent's confidence hat z_i, communication, aggregation and
    argmax; no central node.

    Each step every agent computes hat z_i (:meth:`confidence`), broadcasts it to its neighbours
    xi_i (``env.obs.neighbours``), sums what it holds (:func:`aggregate_confidence`) and takes
    c# = argmax phi_i (ties: first). Its teammates under c# come from ``env.observe_team``.
    Cost per step: up 0, down sum_i |xi_i(t)| * (Omega_s + Omega_z) from the neighbour sets at
    decision time.
    """

    @abc.abstractmethod
    def confidence(self, env: FMAEnv) -> torch.Tensor:
        """hat z ``[B, N, K]`` of every agent for the env's current observation."""

    def __call__(self, env: FMAEnv) -> torch.Tensor:
        phi = aggregate_confidence(self.confidence(env), env.obs.neighbours)
        return pattern_from_confidence(env.tables, phi)

    def cost(self, env: FMAEnv) -> comm.Bits:
        return comm.decentralized(env.obs.neighbours.sum(-1), self.sizes)


class LearnedRule(ConfidenceRule):
    """pi_f (IL/IA-MAPPO): hat z_i = pi_f(h_i), then the communication of
    :class:`ConfidenceRule`."""

    def __init__(self, policy: DivisionPolicy, sizes: comm.MessageSizes = PAPER_SIZES) -> None:
        super().__init__(sizes)
        self.policy = policy

    def confidence(self, env: FMAEnv) -> torch.Tensor:
        """hat z ``[B, N, K]`` of every agent for the env's current observation."""
        h = division_features(env, self.policy.features)
        if h.shape[-1] != self.policy.in_dim:
            raise ValueError(
                f"pi_f takes h_i of {self.policy.in_dim} features but this env gives "
                f"{h.shape[-1]} (N={env.config.num_agents}, K={env.config.num_formations}, "
                f"features={self.policy.features!r}); use a policy imitated for this N, C and "
                "feature set"
            )
        if not bool(torch.isfinite(h).all()):
            raise ValueError("env.obs.local (pi_f's input h_i) contains NaN or inf")
        with torch.no_grad():
            return self.policy(h)


class LocalRule(ConfidenceRule):
    """The central rule at each agent's own estimate of beta (:func:`local_beta`), with no
    network: hat z_i is the rule's one-hot instruction there, then the communication of
    :class:`ConfidenceRule`. The baseline that shows what imitation learning adds to pi_f."""

    def confidence(self, env: FMAEnv) -> torch.Tensor:
        return instruction_from_beta(env.tables, local_beta(env)[..., 0])


# ---- by name ----
RULE_NAMES = ("ce", "central", "lf", "leader", "local", "ran", "random")


def make_rule(name: str | int | DivisionRule | DivisionPolicy | Callable) -> DivisionRule:
    """A division rule by name: ``"ce"``/``"central"`` (pi_f*), ``"lf"``/``"leader"`` (pi_f*',
    a new rule object), ``"local"`` (:class:`LocalRule`), ``"ran"``/``"random"``, a formation
    size (fixed), a
    :class:`DivisionPolicy` (pi_f), a :class:`DivisionRule`, or a plain callable
    ``env -> pattern [B, N]`` (wrapped; its cost is unknown, NaN)."""
    if isinstance(name, DivisionRule):
        return name
    if isinstance(name, DivisionPolicy):
        return LearnedRule(name)
    if callable(name):
        return FunctionRule(name)
    key = name.lower() if isinstance(name, str) else name
    if key in ("ce", "central"):
        return central_rule
    if key in ("lf", "leader"):
        return LeaderFollowerRule()
    if key == "local":
        return LocalRule()
    if key in ("ran", "random"):
        return random_rule
    if (isinstance(key, int) and not isinstance(key, bool)) or (
        isinstance(key, str) and key.isdigit()
    ):
        return fixed_rule(int(key))
    raise ValueError(
        f"division={name!r}: expected one of {', '.join(repr(n) for n in RULE_NAMES)}, a "
        "formation size such as 8 or 4, a DivisionPolicy, or a callable env -> pattern [B, N]"
    )
