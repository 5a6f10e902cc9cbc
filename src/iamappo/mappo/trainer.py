"""The MAPPO trainer: collect rollouts on the batched env, then clipped-surrogate updates.

One actor is shared by the homogeneous agents and sees h'_i (the teammate layout of its pattern);
one centralised critic sees the global state s (CTDE). With ``credit="agent"`` (default) each
agent learns from its own share of R(t) and the critic gives one value per agent; with
``credit="team"`` all agents learn from the shared R(t), one value per env.

The trainer knows no division rule and no stage: a :class:`Task` brings the rule (any callable
``env -> pattern [B, N]``) and the reward; :func:`train` returns the learner, and the stage that
called it writes the artifact.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from iamappo.common.errors import ConfigError, TrainingError
from iamappo.common.networks import Critic, GaussianActor, RunningMeanStd, gaussian_kl
from iamappo.common.run import Run
from iamappo.env.config import FMAConfig
from iamappo.env.core import EVENTS, TERMS, FMAState, RewardTerms, area_penalty, observe
from iamappo.env.fma import FMAEnv, Starts
from iamappo.mappo.config import MAPPOConfig
from iamappo.mappo.gae import compute_gae

RewardFn = Callable[[RewardTerms], torch.Tensor]
"""``reward(terms) -> [B, N]``: each agent's share of the reward a run optimises."""

DivisionFn = Callable[[FMAEnv], torch.Tensor]
"""``division(env) -> pattern [B, N]`` (long, formation sizes): who holds which pattern this
step, e.g. a :class:`~iamappo.hierarchy.rules.DivisionRule`."""

PartnerFn = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
"""``partner(h, pattern) -> (action [B, N, 2], learner_acts [B, N] bool)``, given h'_i
``[B, N, obs_dim]`` under ``pattern [B, N]`` (the learner's own input): a fixed policy
for the agent-steps the learner does not play (e.g. the F4 teacher for the agents the central
rule splits off while an F8 teacher learns); the learner acts, and learns, where
``learner_acts``."""

EPISODE_COLUMNS = (
    "episode/R",
    *(f"episode/{name}" for name in TERMS),
    *(f"episode/{name}" for name in EVENTS),
)
UPDATE_COLUMNS = (
    "loss/policy",
    "loss/value",
    "policy/entropy",
    "policy/approx_kl",
    "policy/clip_fraction",
    "policy/std",
    "value/explained_variance",
    "lr/actor",
    "time/env_steps_per_s",
    "time/rollout_share",
    "env_steps",
)
SELECT_COLUMNS = ("select/R",)
"""Logged by a run with selection (:func:`train`'s ``select``): the actor's score, where taken."""
INIT_KL_COLUMNS = ("policy/kl_init",)
"""Logged by a run with ``init_kl_coef`` > 0: the mean KL(pi_init || pi) of the update."""


def clipped_surrogate(
    ratio: torch.Tensor, advantages: torch.Tensor, clip_coef: float
) -> torch.Tensor:
    """PPO's clipped surrogate loss per sample: ``-min(r A, clip(r, 1 - eps, 1 + eps) A)``.

    ``ratio`` is pi(a | o) / pi_old(a | o); ``advantages`` broadcast against it (``[M, 1]``
    team advantages are shared by the agents of an env); ``clip_coef`` is eps. The minimum is
    the pessimistic bound: a ratio pushed past 1 + eps (A > 0) or below 1 - eps (A < 0) earns
    nothing more and gets no gradient, a ratio that moved the other way keeps its full loss.
    """
    clipped = ratio.clamp(1 - clip_coef, 1 + clip_coef)
    return -torch.min(ratio * advantages, clipped * advantages)


def clipped_value_loss(
    v: torch.Tensor, v_old: torch.Tensor, target: torch.Tensor, value_clip: float
) -> torch.Tensor:
    """The PPO2-style clipped value loss per sample:
    ``1/2 max((v - t)^2, (v_old + clip(v - v_old, -eps, eps) - t)^2)``, eps = ``value_clip``.

    The maximum is the pessimistic bound: a value that moved more than eps from ``v_old``
    towards the target gains nothing (and gets no gradient) beyond the clipped step.
    """
    v_clipped = v_old + (v - v_old).clamp(-value_clip, value_clip)
    return 0.5 * torch.max((v - target) ** 2, (v_clipped - target) ** 2)


def total_reward(terms: RewardTerms) -> torch.Tensor:
    """Each agent's share ``[B, N]`` of R(t), the paper's reward."""
    return terms.paper_share()


def term_reward(name: str) -> RewardFn:
    """Each agent's share ``[B, N]`` of the reward term ``name`` alone (one of ``TERMS``)."""

    def reward(terms: RewardTerms) -> torch.Tensor:
        return terms.share(name)

    return reward


def split_ready_reward(terms: RewardTerms) -> torch.Tensor:
    """Each agent's share ``[B, N]`` of R(t) plus :attr:`RewardTerms.finer`, its 1/c share of
    the R_f its group in each smaller formation c would have on the same positions (in F8: a
    quarter of its F4 team's)."""
    return terms.paper_share() + terms.finer


def shaped_reward(base: RewardFn, weight: float = 1.0) -> RewardFn:
    """``base`` plus ``weight`` x :attr:`RewardTerms.shape`, each agent's share of its group's
    formation error without the tolerance phi_f: a group collapsed to a point pays its
    template's circumradius, where R_f charges it 0.15 m in F8 and nothing in F4."""

    def reward(terms: RewardTerms) -> torch.Tensor:
        return base(terms) + weight * terms.shape

    return reward


def slotted_reward(base: RewardFn, weight: float) -> RewardFn:
    """``base`` plus ``weight`` x :attr:`RewardTerms.slot`, -k_f x each agent's distance from
    its own vertex of its group's template. Each agent is charged for its own place, so one
    agent that leaves a point gains alone, where the shape term (a max over the group) moves
    only when every agent has (a learner's shaping: evaluation uses R)."""

    def reward(terms: RewardTerms) -> torch.Tensor:
        return base(terms) + weight * terms.slot

    return reward


def edged_reward(base: RewardFn, config: FMAConfig, margin: float) -> RewardFn:
    """``base`` plus each agent's R_a as if the target area's edge were ``margin`` metres
    closer to its centre: -k_a exp(alpha ||p_i||), capped at phi_m, for ||p_i|| > r_T -
    margin. R_a itself charges an agent only once it is out, on the rare steps it is; this
    charges the steps that lead there (a learner's shaping: evaluation uses R)."""
    edge = config.target_radius - margin

    def reward(terms: RewardTerms) -> torch.Tensor:
        return base(terms) + area_penalty(config, terms.radius, edge)

    return reward


def attracted_reward(w_at: float = 1.0) -> RewardFn:
    """Each agent's share ``[B, N]`` of R(t) + w_at R_at (eq. vf): the pull of the groups'
    centres together, alternative training's reward (and a teacher's shaping at w_at = 1)."""

    def reward(terms: RewardTerms) -> torch.Tensor:
        return total_reward(terms) + w_at * terms.share("R_at")

    return reward


REWARDS: dict[str, RewardFn] = {
    "R": total_reward,
    "R+split": split_ready_reward,
    "R+shape": shaped_reward(total_reward),
    "R+split+shape": shaped_reward(split_ready_reward),
    "R+R_at": attracted_reward(),
    **{name: term_reward(name) for name in ("R_f", "R_a", "R_e")},
}
"""Rewards a run can optimise by name: the paper's R, R with split readiness, with the
tolerance-free formation error (shape) or with R_at (a teacher's shaping, docs/assumptions.md),
or one of R's terms alone (ablations)."""


@dataclasses.dataclass
class Task:
    """What a MAPPO run optimises: who picks the pattern each step, which reward, where its
    training episodes begin (``starts``; None: the task's own initial states), and who plays
    the agent-steps the learner does not (``partner``; None: the learner plays them all)."""

    division: DivisionFn
    reward: RewardFn = total_reward
    starts: Starts | None = None
    partner: PartnerFn | None = None


@dataclasses.dataclass
class Rollout:
    """One iteration's experience; leading axes ``[T, B]``."""

    obs: torch.Tensor  # [T, B, N, obs_dim] h'_i
    state: torch.Tensor  # [T, B, state_dim] s (then the patterns: MAPPOConfig.critic_pattern)
    action: torch.Tensor  # [T, B, N, 2] the learner's samples (a partner's steps: unplayed)
    logp: torch.Tensor  # [T, B, N] log pi_old(a | o)
    value: torch.Tensor  # [T, B, N] (agent credit) or [T, B] (team) V_old(s), normalised units
    reward: torch.Tensor  # like value
    next_value: torch.Tensor  # like value: bootstrap after t (denormalised), 0 if terminated
    done: torch.Tensor  # [T, B] bool
    acts: torch.Tensor | None = None  # [T, B, N] bool: the learner's agent-steps (None: all)


class MAPPO:
    """Everything that learns: actor, critic, their optimisers, the value normaliser, the RNGs."""

    def __init__(
        self, obs_dim: int, state_dim: int, num_agents: int, config: MAPPOConfig, id_dim: int = 0
    ) -> None:
        self.config = config
        dev = torch.device(config.device)
        torch.manual_seed(config.seed)
        self.actor = GaussianActor(
            obs_dim,
            2,
            config.hidden_sizes,
            config.init_log_std,
            config.inputs,
            id_dim,
            own_id=num_agents if config.actor_id else 0,
        ).to(dev)
        self.actor.log_std.requires_grad_(config.learn_std)
        heads = num_agents if config.credit == "agent" else 1
        extra = num_agents if config.critic_pattern else 0
        self.critic = Critic(
            state_dim + extra, config.hidden_sizes, heads, config.inputs, extra_dim=extra
        ).to(dev)
        self.value_norm = RunningMeanStd().to(dev)
        self.actor_opt = torch.optim.Adam(
            self.actor.parameters(), lr=config.actor_lr, eps=1e-5, fused=True
        )
        self.critic_opt = torch.optim.Adam(
            self.critic.parameters(), lr=config.critic_lr, eps=1e-5, fused=True
        )
        self.action_rng = torch.Generator(dev).manual_seed(config.seed + 1)
        self.minibatch_rng = torch.Generator("cpu").manual_seed(config.seed + 2)
        self.selected: dict[str, int | float] | None = None  # set by train's selection
        self.init_actor: GaussianActor | None = None  # set by hold_init (init_kl_coef)

    def hold_init(self) -> None:
        """Keep a frozen copy of the actor as it is now: pi_init of ``init_kl_coef``."""
        self.init_actor = copy.deepcopy(self.actor).requires_grad_(False)

    def values(self, state: torch.Tensor) -> torch.Tensor:
        """Denormalised V(s) ``[...]``."""
        return self.denormalize(self.critic(state))

    def critic_input(self, state: torch.Tensor, pattern: torch.Tensor) -> torch.Tensor:
        """What the critic sees: ``state [B, state_dim]``, followed by ``pattern [B, N]`` over N
        with ``config.critic_pattern``."""
        if not self.config.critic_pattern:
            return state
        return torch.cat([state, pattern.to(state.dtype) / pattern.shape[-1]], -1)

    def denormalize(self, value: torch.Tensor) -> torch.Tensor:
        """Critic outputs in return units (identity without value normalisation)."""
        return self.value_norm.denormalize(value) if self.config.value_norm else value

    def set_progress(self, fraction: float) -> None:
        """Learning rates for the fraction of the budget spent so far."""
        scale = 1.0 - fraction if self.config.lr_schedule == "linear" else 1.0
        schedule = (
            (self.actor_opt, self.config.actor_lr),
            (self.critic_opt, self.config.critic_lr),
        )
        for opt, base in schedule:
            for group in opt.param_groups:
                group["lr"] = base * scale

    def update(self, rollout: Rollout, train_actor: bool = True) -> dict[str, float]:
        """GAE, then ``update_epochs`` passes of clipped-surrogate minibatch updates; with
        ``train_actor`` False only the critic learns, and the actor, its input statistics and
        its optimiser stay as they are (its losses are still reported)."""
        c = self.config
        old_values = self.denormalize(rollout.value)
        advantages, returns = compute_gae(
            rollout.reward,
            old_values,
            rollout.next_value,
            per_env(rollout.done, rollout.value),
            c.gamma,
            c.gae_lambda,
        )
        if c.value_norm:
            self.value_norm.update(returns)
            targets = self.value_norm.normalize(returns)
        else:
            targets = returns
        t, b, n = rollout.logp.shape
        flat = t * b
        acts = None if rollout.acts is None else rollout.acts.reshape(flat, n)
        obs = rollout.obs.reshape(flat, n, -1)
        action = rollout.action.reshape(flat, n, 2)
        logp_old = rollout.logp.reshape(flat, n)
        state = rollout.state.reshape(flat, -1)
        v_old = rollout.value.reshape(flat, -1)  # [flat, N] or [flat, 1]
        adv = advantages.reshape(flat, -1)
        target = targets.reshape(flat, -1)
        size = flat // c.num_minibatches
        init_mean = None
        if c.init_kl_coef > 0:
            if self.init_actor is None:
                raise TrainingError("init_kl_coef > 0 needs pi_init: call hold_init first")
            with torch.no_grad():
                init_mean = self.init_actor(obs)
        # the networks' inputs have no weights and their statistics are frozen until the end
        # of the update: computed once here, not once per minibatch and epoch
        with torch.no_grad():
            obs_in, state_in = self.actor.prepare(obs), self.critic.prepare(state)
        batch = (obs_in, action, logp_old, adv, state_in, v_old, target)
        names = ("pg", "v", "kl", "clip") + (() if init_mean is None else ("kl_init",))
        stats: dict[str, list[float]] = {k: [] for k in names}
        for _ in range(c.update_epochs):
            order = torch.randperm(flat, generator=self.minibatch_rng).to(obs.device)
            for start in range(0, flat, size):
                idx = order[start : start + size]
                # x[idx] as index_select: the same rows, several times faster on CPU
                rows = [x.index_select(0, idx) for x in batch]
                extra = [None if x is None else x.index_select(0, idx) for x in (acts, init_mean)]
                self._minibatch(*rows, stats, *extra, train_actor=train_actor)
        # input statistics move between iterations only, so the ratio of the first minibatch is 1
        if c.update_obs_norm and train_actor:
            self.actor.obs_norm.update(self.actor.features(rollout.obs))
        self.critic.state_norm.update(self.critic.features(rollout.state))
        var = returns.var()
        explained = 1.0 - (returns - old_values).var() / var if var > 0 else torch.tensor(0.0)
        mean = {k: sum(v) / len(v) for k, v in stats.items()}
        extra = {"policy/kl_init": mean["kl_init"]} if "kl_init" in mean else {}
        return extra | {
            "loss/policy": mean["pg"],
            "loss/value": mean["v"],
            "policy/entropy": float(self.actor.entropy().detach()),
            "policy/approx_kl": mean["kl"],
            "policy/clip_fraction": mean["clip"],
            "policy/std": float(self.actor.log_std.detach().exp().mean()),
            "value/explained_variance": float(explained),
            "lr/actor": self.actor_opt.param_groups[0]["lr"],
        }

    def _minibatch(
        self,
        obs_in: torch.Tensor,
        action: torch.Tensor,
        logp_old: torch.Tensor,
        adv: torch.Tensor,
        state_in: torch.Tensor,
        v_old: torch.Tensor,
        target: torch.Tensor,
        stats: dict[str, list[float]],
        acts: torch.Tensor | None = None,
        init_mean: torch.Tensor | None = None,
        train_actor: bool = True,
    ) -> None:
        c = self.config
        # policy: clipped surrogate, each agent a sample; [M, 1] advantages (team credit) are
        # shared by the agents of an env. With a partner, only the learner's agent-steps
        # (``acts [M, N]``) count, in the advantages' statistics as in the loss.
        if acts is None:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        else:
            own = adv.expand_as(acts)[acts]
            if own.numel() > 1:  # else nothing of the learner's to normalise by, or to learn
                adv = (adv - own.mean()) / (own.std() + 1e-8)
        mean = self.actor.head(obs_in)  # obs_in, state_in: the networks' prepared inputs
        logp = self.actor.log_prob(mean, action)  # [M, N]
        logratio = logp - logp_old
        ratio = logratio.exp()
        pg = learner_mean(clipped_surrogate(ratio, adv, c.clip_coef), acts)
        actor_loss = pg - c.ent_coef * self.actor.entropy()
        kl_init = None
        if init_mean is not None:  # KL(pi_init || pi), init_kl_coef
            init_log_std = self.init_actor.log_std
            kl_init = learner_mean(
                gaussian_kl(init_mean, init_log_std, mean, self.actor.log_std), acts
            )
            actor_loss = actor_loss + c.init_kl_coef * kl_init
        # value: PPO2-style clipped loss in normalised units
        v = self.critic.head(state_in).reshape(v_old.shape)
        value_loss = clipped_value_loss(v, v_old, target, c.value_clip).mean()
        if not (torch.isfinite(actor_loss) and torch.isfinite(value_loss)):
            raise TrainingError(
                f"non-finite loss (policy {actor_loss.item()}, value {value_loss.item()}): "
                "lower actor_lr / critic_lr, or check the rewards for inf/NaN"
            )
        actor = ((self.actor_opt, actor_loss, self.actor),) if train_actor else ()
        for opt, loss, module in (*actor, (self.critic_opt, value_loss, self.critic)):
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(module.parameters(), c.max_grad_norm)
            opt.step()
        with torch.no_grad():
            stats["pg"].append(float(pg))
            stats["v"].append(float(value_loss))
            stats["kl"].append(float(((ratio - 1) - logratio).mean()))
            stats["clip"].append(float(((ratio - 1).abs() > c.clip_coef).float().mean()))
            if kl_init is not None:
                stats["kl_init"].append(float(kl_init))

    def state_tree(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "value_norm": self.value_norm.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "rng": {
                "action": self.action_rng.get_state(),
                "minibatch": self.minibatch_rng.get_state(),
            },
        }

    def load_tree(self, tree: dict[str, Any]) -> None:
        dev = torch.device(self.config.device)
        self.actor.load_state_dict(tree["actor"])
        self.critic.load_state_dict(tree["critic"])
        self.value_norm.load_state_dict(tree["value_norm"])
        self.actor_opt.load_state_dict(tree["actor_opt"])
        self.critic_opt.load_state_dict(tree["critic_opt"])
        self.action_rng.set_state(tree["rng"]["action"].to("cpu" if dev.type == "cpu" else dev))
        self.minibatch_rng.set_state(tree["rng"]["minibatch"])


def learner_mean(loss: torch.Tensor, acts: torch.Tensor | None) -> torch.Tensor:
    """The mean of ``loss [M, N]`` (or ``[M, 1]``, broadcast) over the learner's agent-steps
    ``acts [M, N]`` (None: all of them)."""
    if acts is None:
        return loss.mean()
    return (loss * acts * (acts.numel() / acts.sum().clamp_min(1))).mean()


def per_env(mask: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``mask [T?, B]`` viewed to broadcast against ``like`` (``[..., B]`` or ``[..., B, N]``)."""
    return mask.view(*mask.shape, *([1] * (like.dim() - mask.dim())))


def collect_rollout(
    env: FMAEnv,
    learner: MAPPO,
    task: Task,
    steps: int,
    partial: torch.Tensor | None = None,
) -> tuple[Rollout, list]:
    """Run ``steps`` steps in every env; returns the rollout and the finished episodes' states.

    ``partial [B]`` marks envs whose current episode did not start at t = 0 (staggered starts);
    their episode is left out of the finished list, and the mark is cleared when it ends.
    """
    finished: list[tuple[torch.Tensor, FMAState]] = []
    records: dict[str, list[torch.Tensor]] = {f.name: [] for f in dataclasses.fields(Rollout)}
    with torch.no_grad():
        for _ in range(steps):
            pattern = task.division(env)
            obs = env.observe_team(pattern)[0]
            state = learner.critic_input(env.obs.state, pattern)
            action, logp = learner.actor.sample(obs, learner.action_rng)
            played = action
            if task.partner is not None:  # the record keeps the learner's own sample
                other, acts = task.partner(obs, pattern)
                played = torch.where(acts.unsqueeze(-1), action, other)
                records["acts"].append(acts)
            value = learner.critic(state)
            result = env.step(played, pattern)
            next_value = torch.zeros_like(value)
            reward = task.reward(result.reward)
            if reward.shape != result.reward.agent.shape[:2]:
                raise TrainingError(
                    f"the task's reward gave shape {tuple(reward.shape)}; a RewardFn returns each "
                    f"agent's share, shape {tuple(result.reward.agent.shape[:2])} = [B, N]"
                )
            if learner.config.credit == "team":
                reward = reward.sum(-1)
            if bool(result.done.any()):
                alive = per_env(~result.terminated, value)
                final_state = learner.critic_input(
                    result.final_obs.state, result.final_state.pattern
                )
                final = learner.values(final_state) * alive
                next_value = torch.where(per_env(result.done, value), final, next_value)
                whole = result.done if partial is None else result.done & ~partial
                finished.append((whole, result.final_state))
                if partial is not None:
                    partial &= ~result.done
            for name, x in (
                ("obs", obs),
                ("state", state),
                ("action", action),
                ("logp", logp),
                ("value", value),
                ("reward", reward),
                ("next_value", next_value),
                ("done", result.done),
            ):
                records[name].append(x)
        # bootstrap values of the next states inside episodes
        values = torch.stack(records["value"])
        last = learner.critic_input(env.obs.state, env.state.pattern)
        after = torch.cat([values[1:], learner.critic(last)[None]])
        after = learner.denormalize(after)
        done = per_env(torch.stack(records["done"]), values)
        next_value = torch.where(done, torch.stack(records["next_value"]), after)
    rollout = Rollout(
        **{k: torch.stack(v) for k, v in records.items() if k not in ("next_value", "acts")},
        next_value=next_value,
        acts=torch.stack(records["acts"]) if records["acts"] else None,
    )
    return rollout, finished


def episode_metrics(finished: list[tuple[torch.Tensor, FMAState]]) -> dict[str, float]:
    """Means over the episodes that ended in an iteration (empty if none ended)."""
    finished = [(d, s) for d, s in finished if bool(d.any())]
    if not finished:
        return {}
    returns = torch.cat([s.episode_return[d] for d, s in finished])
    terms = torch.cat([s.episode_terms[d] for d, s in finished])
    events = torch.cat([s.episode_events[d] for d, s in finished])
    values = [returns.mean(), *terms.mean(0), *events.mean(0)]
    return {k: float(v) for k, v in zip(EPISODE_COLUMNS, values, strict=True)}


def train(
    env_config: FMAConfig,
    config: MAPPOConfig,
    task: Task,
    run_dir: str | Path,
    run_meta: Mapping[str, Any],
    resume: bool = False,
    progress: bool = True,
    init_actor: dict[str, torch.Tensor] | None = None,
    select: Callable[[GaussianActor], float] | None = None,
    select_every: int = 0,
    select_restart: bool = False,
    rescore: Callable[[GaussianActor], float] | None = None,
    rescore_top: int = 0,
) -> MAPPO:
    """Train to ``config.total_env_steps``; return the learner (the caller saves the actor).

    ``run_dir`` receives ``checkpoints/`` (every ``config.checkpoint_every`` iterations and the
    last), ``metrics.csv`` and ``tensorboard/`` (one row per iteration, :data:`EPISODE_COLUMNS`
    and :data:`UPDATE_COLUMNS`), through :class:`~iamappo.common.run.Run`.

    Args:
        run_meta: description of the run (configs, stage, upstream identities), as
            :class:`~iamappo.common.run.Run` takes it; a resumed run must match it.
        resume: continue from the newest checkpoint in ``run_dir`` (bit-identical on CPU);
            without it a directory that holds a run is refused (TrainingError).
        init_actor: actor weights to start from (fine-tuning); a resumed run goes on from its
            checkpoint's, and still holds these as pi_init (``config.init_kl_coef``): pass
            the same ones (the checkpoint does not keep them; a stage's ``run_meta`` names
            its upstream, which a resume must match).
        select: with ``select_every`` > 0, a score of the actor (higher is better) taken
            before the first iteration, every ``select_every`` iterations and after the last
            (logged as ``select/R``); the learner returned then holds the best-scoring actor
            instead of the last, and ``learner.selected`` says which (``{"step", "score"}``,
            step 0: the actor it started from). It must not draw on the training's RNGs, so
            the training itself is the same with or without it.
        select_restart: after a score below the best so far, go on training from the best
            actor (its weights and input statistics; the critic and both optimisers' states
            go on as they are); the training then depends on the scores.
        rescore: with ``rescore_top`` > 0, a second score of the actor (higher is better,
            on other and usually more episodes than ``select``'s), taken once after the last
            iteration of each of the ``rescore_top`` best-scored actors of ``select`` (ties:
            the earlier one first); the learner then holds the best of them by this score,
            ``learner.selected`` adds its ``"rescored"`` score and every candidate's
            (``"candidates"``: step, score, rescored, the best by ``select`` first). A
            resumed run keeps its candidates.
    """
    if select_every < 0 or (select_every > 0) != (select is not None):
        raise ValueError(f"select_every={select_every}: > 0 with a select function, else 0")
    if select_restart and select is None:
        raise ValueError("select_restart needs the scores of a select function")
    has_rescore = rescore is not None
    if rescore_top < 0 or (rescore_top > 0) != has_rescore or (has_rescore and select is None):
        raise ValueError(
            f"rescore_top={rescore_top}: > 0 with a rescore function and a select function, "
            "else 0 without a rescore function"
        )
    if config.init_kl_coef > 0 and init_actor is None:
        raise ConfigError(
            f"init_kl_coef={config.init_kl_coef:g} needs train(init_actor=...), the pi_init "
            "it keeps the policy near, and none was given: set init_kl_coef to 0, or "
            "fine-tune (stage finetune) instead"
        )
    env = FMAEnv(
        env_config,
        num_envs=config.num_envs,
        device=config.device,
        seed=config.seed,
        starts=task.starts,
    )
    # stagger the episodes: with all envs in one phase, each iteration sees one slice of the
    # episode and the value targets swing from iteration to iteration
    env.state.t = torch.randint(
        env_config.episode_length, (config.num_envs,), generator=env.generator, device=env.device
    )
    partial = env.state.t > 0
    learner = MAPPO(
        env_config.team_obs_dim,
        env_config.state_dim,
        env_config.num_agents,
        config,
        env_config.id_dim,
    )
    total = config.num_iterations
    run = Run(
        run_dir,
        run_meta,
        EPISODE_COLUMNS
        + UPDATE_COLUMNS
        + (SELECT_COLUMNS if select is not None else ())
        + (INIT_KL_COLUMNS if config.init_kl_coef > 0 else ()),
        total,
        resume=resume,
        progress=progress,
        desc="MAPPO",
        unit="it",
        checkpoint_every=config.checkpoint_every,
        keep_checkpoints=config.keep_checkpoints,
    )
    if init_actor is not None:  # a resumed run too: it is pi_init of init_kl_coef
        learner.actor.load_state_dict(init_actor)
        if not config.learn_std:
            with torch.no_grad():
                learner.actor.log_std.fill_(config.init_log_std)
        if config.init_kl_coef > 0:
            learner.hold_init()
    if run.restored is not None:
        tree = run.restored
        learner.load_tree(tree["learner"])
        env.state = FMAState(**{k: v.to(env.device) for k, v in tree["env_state"].items()})
        env.obs = observe(env.config, env.tables, env.state)
        env.generator.set_state(tree["env_rng"])
        partial = tree["partial"].to(env.device)

    def scored(step: int) -> dict[str, Any]:
        weights = learner.actor.state_dict()
        return {
            "score": torch.tensor(float(select(learner.actor)), dtype=torch.float64),
            "step": torch.tensor(step),
            "actor": {k: v.detach().clone() for k, v in weights.items()},
        }

    best: dict[str, Any] = {}
    top: list[dict[str, Any]] = []  # rescore_top's candidates, the best-scored first
    if select is not None:
        best = run.restored["select"] if run.restored is not None else scored(0)
    if rescore is not None:
        top = run.restored["select_top"] if run.restored is not None else [best]

    def state() -> dict[str, Any]:
        tree = {
            "learner": learner.state_tree(),
            "env_state": dataclasses.asdict(env.state),
            "env_rng": env.generator.get_state(),
            "partial": partial.clone(),
        }
        tree |= {"select": best} if select is not None else {}
        return tree | ({"select_top": top} if rescore is not None else {})

    with run:
        while not run.finished:
            learner.set_progress(run.step / total)
            start = time.perf_counter()
            rollout, finished = collect_rollout(env, learner, task, config.rollout_steps, partial)
            collected = time.perf_counter()
            metrics = learner.update(rollout, train_actor=run.step >= config.critic_warmup)
            elapsed = time.perf_counter() - start
            metrics |= episode_metrics(finished)
            metrics |= {
                "time/env_steps_per_s": config.steps_per_iteration / elapsed,
                "time/rollout_share": (collected - start) / elapsed,
                "env_steps": (run.step + 1) * config.steps_per_iteration,
            }
            if select is not None and ((run.step + 1) % select_every == 0 or run.step + 1 == total):
                now = scored(run.step + 1)
                metrics["select/R"] = float(now["score"])
                if rescore is not None:  # a stable sort: a tie ranks after the earlier
                    top = sorted([*top, now], key=lambda c: -float(c["score"]))[:rescore_top]
                if now["score"] > best["score"]:
                    best = now
                elif select_restart and now["score"] < best["score"]:
                    learner.actor.load_state_dict(best["actor"])
            postfix = {"R": f"{metrics['episode/R']:.1f}"} if "episode/R" in metrics else None
            run.advance(metrics, state=state, postfix=postfix)
    if select is not None:
        learner.actor.load_state_dict(best["actor"])
        learner.selected = {"step": int(best["step"]), "score": float(best["score"])}
    if rescore is not None:
        candidates = []
        for c in top:
            learner.actor.load_state_dict(c["actor"])
            step, score = int(c["step"]), float(c["score"])
            candidates.append(
                {"step": step, "score": score, "rescored": float(rescore(learner.actor))}
            )
        kept = max(range(len(top)), key=lambda i: candidates[i]["rescored"])  # ties: the first
        learner.actor.load_state_dict(top[kept]["actor"])
        learner.selected = candidates[kept] | {"candidates": candidates}
    return learner
