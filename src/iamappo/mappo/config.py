"""Hyperparameters of the MAPPO trainer."""

from __future__ import annotations

import dataclasses
import functools
import typing

from iamappo.common.config import ConfigBase
from iamappo.common.networks import INPUTS

MAX_LOG_STD = 20.0
"""Largest ``|init_log_std|``. The policy's log-density divides by std^2 = exp(2 log std),
which float32 holds only for |log std| < 44 (beyond, std^2 is 0 or inf and the losses NaN);
20 (std from 2e-9 to 5e8) leaves room for learning to move it and refuses no sane value."""


@dataclasses.dataclass(frozen=True)
class MAPPOConfig(ConfigBase):
    """MAPPO with CTDE (paper eq. (MAPPO update)); defaults are those we ship for the teachers."""

    num_envs: int = 128
    """B, parallel envs collecting experience."""
    rollout_steps: int = 25
    """Steps per env per iteration; an iteration has B x rollout_steps env-steps."""
    total_env_steps: int = 1_000_000
    """Training budget in env-steps (B x steps over all iterations)."""
    gamma: float = 0.8
    """Discount (paper, Table II)."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_coef: float = 0.2
    """PPO ratio clip epsilon."""
    value_clip: float = 0.2
    """Clip of the value change per update, in normalised value units (PPO2-style clipped loss)."""
    ent_coef: float = 0.0
    """Entropy bonus coefficient."""
    actor_lr: float = 5e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 5e-4
    """Adam learning rate of the critic."""
    lr_schedule: str = "linear"
    """``linear`` (decay to 0 over the budget) or ``constant``."""
    update_epochs: int = 10
    """Passes over each rollout."""
    num_minibatches: int = 4
    """Minibatches per pass, each of B x rollout_steps / num_minibatches steps (all N agents)."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip, actor and critic separately."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden widths of actor and critic."""
    inputs: str = "raw"
    """What actor and critic compute on (``common.networks.INPUTS``): ``raw`` observations and
    states, or ``relative``: positions relative to the agent (actor) and to the swarm's centre
    (critic), a fixed function inside the networks; see docs/assumptions.md."""
    init_log_std: float = -0.5
    """Initial log std of the Gaussian policy."""
    update_obs_norm: bool = True
    """Update the actor's input statistics between iterations; False keeps the initial
    actor's (fine-tuning: the statistics are part of the function pi_s was trained to be)."""
    learn_std: bool = True
    """Learn the log std; False holds it at ``init_log_std`` all run (also over a policy
    loaded with ``init_actor``), so training explores exactly that much."""
    credit: str = "agent"
    """``agent``: each agent learns from its own share of R (its R_a and R_e terms and its
    group's R_f split among the group), with a critic that gives one value per agent;
    ``team``: every agent learns from the shared R(t) with one value per env. The shares sum
    to R(t), so both optimise the paper's reward; see docs/assumptions.md."""
    value_norm: bool = True
    """Train the critic on returns normalised by their running mean and std."""
    critic_pattern: bool = False
    """The critic also sees each agent's pattern of the step (its formation size over N, N
    floats after s). The division rule picks the patterns; under a learned rule (pi_f) they are
    no simple function of s. Where the next pattern is not picked yet (the rollout's last step,
    an episode's final state) the pattern just held stands in."""
    actor_id: bool = False
    """The actor appends the one-hot of each agent's index over the N agents to its normalised
    input (``GaussianActor.own_id``; h'_i itself is unchanged), so that agents standing in one
    place can act differently. Fine-tuning widens pi_s with these inputs, their first-layer
    weights at zero, so the run starts from pi_s exactly (docs/hierarchy.md)."""
    init_kl_coef: float = 0.0
    """Weight of KL(pi_init || pi) in the actor's loss, the mean over the learner's agent-steps:
    pi_init is the actor the run started from (``train``'s ``init_actor``; in fine-tuning,
    pi_s), frozen, with its log std set to ``init_log_std`` where ``learn_std`` is False, so
    the term keeps the policy near it. At equal stds sigma it is ||mu - mu_init||^2 /
    (2 sigma^2) per agent-step (50 ||mu - mu_init||^2 at fine-tuning's 0.1), so its scale
    goes with the std. 0: no term; > 0 needs an initial actor."""
    critic_warmup: int = 0
    """Iterations at the start of training in which only the critic learns: the actor (its
    weights, input statistics and optimiser) stays as it started, while the critic, which
    fine-tuning starts from scratch, learns the values of the policy it will judge
    (docs/assumptions.md). They count toward ``total_env_steps``, and the learning-rate
    schedule runs through them. 0: none."""
    seed: int = 0
    """Seed of the env, the action noise and the minibatch order."""
    device: str = "cpu"
    """Torch device."""
    checkpoint_every: int = 20
    """Iterations between checkpoints (the last iteration always saves)."""
    keep_checkpoints: int = 3
    """Checkpoints kept on disk."""

    def validate(self) -> None:
        """Value checks; the types are checked by ConfigBase."""
        self.need_seed()
        need = self.need
        self.need_finite(*_float_fields())
        for name in ("num_envs", "rollout_steps", "update_epochs", "num_minibatches"):
            need(getattr(self, name) >= 1, name, "must be >= 1")
        for name in ("checkpoint_every", "keep_checkpoints", "total_env_steps"):
            need(getattr(self, name) >= 1, name, "must be >= 1")
        need(0 < self.gamma <= 1, "gamma", "must be in (0, 1]")
        need(0 <= self.gae_lambda <= 1, "gae_lambda", "must be in [0, 1]")
        for name in ("clip_coef", "value_clip", "actor_lr", "critic_lr", "max_grad_norm"):
            need(getattr(self, name) > 0, name, "must be > 0")
        need(self.ent_coef >= 0, "ent_coef", "must be >= 0")
        need(self.init_kl_coef >= 0, "init_kl_coef", "must be >= 0 (0: no term)")
        need(
            0 <= self.critic_warmup < self.num_iterations,
            "critic_warmup",
            f"must be in [0, {self.num_iterations}), under the run's iterations "
            "(total_env_steps / (num_envs x rollout_steps)), or the actor never learns",
        )
        need(
            abs(self.init_log_std) <= MAX_LOG_STD,
            "init_log_std",
            f"must be in [-{MAX_LOG_STD:g}, {MAX_LOG_STD:g}] (see mappo.config.MAX_LOG_STD)",
        )
        need(self.credit in ("agent", "team"), "credit", "'agent' or 'team'")
        need(self.inputs in INPUTS, "inputs", f"one of {list(INPUTS)}")
        need(self.lr_schedule in ("linear", "constant"), "lr_schedule", "'linear' or 'constant'")
        need(
            len(self.hidden_sizes) >= 1 and all(h >= 1 for h in self.hidden_sizes),
            "hidden_sizes",
            "at least one layer, widths >= 1",
        )
        need(
            (self.num_envs * self.rollout_steps) % self.num_minibatches == 0,
            "num_minibatches",
            f"must divide num_envs x rollout_steps = {self.num_envs * self.rollout_steps}",
        )

    @property
    def steps_per_iteration(self) -> int:
        """Env-steps per iteration, B x rollout_steps."""
        return self.num_envs * self.rollout_steps

    @property
    def num_iterations(self) -> int:
        """Iterations needed to spend ``total_env_steps`` (rounded up)."""
        return -(-self.total_env_steps // self.steps_per_iteration)


@functools.cache
def _float_fields() -> tuple[str, ...]:
    """Fields of :class:`MAPPOConfig` that hold a float: every one must be finite."""
    return tuple(n for n, hint in typing.get_type_hints(MAPPOConfig).items() if hint is float)
