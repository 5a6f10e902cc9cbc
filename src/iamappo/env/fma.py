"""``FMAEnv``: B parallel FMA episodes on one device, with masked autoreset."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import torch

from iamappo.env import core
from iamappo.env.config import FMAConfig
from iamappo.env.core import Events, FMAState, Observation, RewardTerms, Tables

Starts = Callable[[FMAState, torch.Generator], FMAState]
"""``starts(fresh, generator) -> states``: where an env's episodes begin, given the task's own B
initial states ``fresh`` and the env's generator. Training may start episodes elsewhere (e.g.
:class:`~iamappo.hierarchy.starts.StatePool`); evaluation always starts on the task's own."""


@dataclasses.dataclass
class StepResult:
    """What :meth:`FMAEnv.step` returns. All tensors lead with the env axis B."""

    obs: Observation  # of the next state; for envs that just ended, of their fresh episode
    reward: RewardTerms  # R(t) and its terms for the step just taken
    terminated: torch.Tensor  # [B] bool; the FMA task never terminates, always False
    truncated: torch.Tensor  # [B] bool; True after T steps (bootstrap from final_obs)
    events: Events  # per-step event counts
    neighbour_count: torch.Tensor  # [B, N] |xi_i(t)|, for communication accounting
    final_obs: Observation  # of the post-step state before any autoreset
    final_state: FMAState  # post-step state before any autoreset; its episode_* sums are
    #                        the finished episode's statistics where ``done``

    @property
    def done(self) -> torch.Tensor:
        """``[B]`` terminated | truncated."""
        return self.terminated | self.truncated


class FMAEnv:
    """The paper's FMA task (section II) for B parallel episodes as batched tensors.

    Observation (see :class:`~iamappo.env.core.Observation`), all raw, in metres and m/s:
        ``own`` o_i^- = [p_i, v_i, p_e]; ``local`` o_i = own + (p_j, v_j) of every other agent in
        index order, zeroed unless j is within delta_com; ``team`` h'_i = own + (p_j, v_j) of
        agent i's teammates under its pattern, zero-padded to max(C)-1 slots and zeroed when out
        of range; ``state`` s for the critic.
    Action: ``[B, N, 2]`` acceleration per agent, clipped to [-1, 1], times ``accel_gain``; any
        floating dtype, cast to the env's ``dtype``; the step records no autograd graph, so a
        policy's output can be passed as it is.
    Pattern: ``[B, N]`` formation size c in C each agent holds during the step; it sets the
        agent's max speed and its group {i} U m_i^c.
    Reward: shared, R(t) = R_f + R_a + R_e (eq. total rewards) of the post-step state; R_at
        (eq. vf) is returned apart for alternative training.
    ``dtype``: the floating dtype of the state and observations, torch's default when the env
        was built (float32).
    Episode end: truncated after T steps, never terminated. Finished envs reset in place; their
        last observation and statistics stay in ``final_obs`` and ``final_state``.
    Starts: episodes begin on the task's initial states (:func:`~iamappo.env.core.initial_state`)
        unless ``starts`` (:data:`Starts`) moves them, on reset and on every autoreset.
    """

    def __init__(
        self,
        config: FMAConfig | None = None,
        num_envs: int = 1,
        device: str | torch.device = "cpu",
        seed: int = 0,
        check_inputs: bool = True,
        starts: Starts | None = None,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs={num_envs}: must be >= 1")
        self.config = config or FMAConfig()
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.check_inputs = check_inputs
        self.starts = starts
        self.tables = Tables(self.config, self.device)
        self.generator = torch.Generator(device=self.device)
        self.reset(seed)
        self.dtype = self.state.p.dtype

    def reset(self, seed: int | None = None) -> Observation:
        """Start B new episodes; ``seed`` re-seeds the env's generator."""
        if seed is not None:
            self.generator.manual_seed(seed)
        self.state = self._initial()
        self.obs = core.observe(self.config, self.tables, self.state)
        return self.obs

    def _initial(self) -> FMAState:
        fresh = core.initial_state(self.config, self.tables, self.num_envs, self.generator)
        return fresh if self.starts is None else self.starts(fresh, self.generator)

    @torch.no_grad()
    def step(self, action: torch.Tensor, pattern: torch.Tensor | None = None) -> StepResult:
        """Advance every env by one step; ``pattern=None`` keeps each agent's current pattern.

        The step records no autograd graph, so nothing it keeps or returns holds one, whatever
        its inputs (a policy's output that requires grad included); ``action [B, N, 2]`` is
        cast to :attr:`dtype` (a float32 action is used as it is).
        """
        pattern = self.state.pattern if pattern is None else pattern
        if self.check_inputs:
            self._check_action(action)
            self._check_pattern(pattern)
        action = action.to(self.dtype)
        state, obs, reward, events = core.step(
            self.config, self.tables, self.state, action, pattern
        )
        truncated = state.t >= self.config.episode_length
        terminated = torch.zeros_like(truncated)
        final_state, final_obs = state, obs
        done = truncated | terminated
        if bool(done.any()):
            state = core._where(done, self._initial(), state)
            obs = core.observe(self.config, self.tables, state)
        self.state, self.obs = state, obs
        return StepResult(
            obs=obs,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            events=events,
            neighbour_count=final_obs.neighbours.sum(-1),
            final_obs=final_obs,
            final_state=final_state,
        )

    def observe_team(self, pattern: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """pi_s's input h'_i ``[B, N, team_obs_dim]`` and its slot mask ``[B, N, S]``
        if agents chose ``pattern [B, N]``.

        Division rules decide the pattern after observing; this reshapes the current
        observation for their choice (paper: observation reshape).
        """
        if self.check_inputs:
            self._check_pattern(pattern)
        if torch.equal(pattern, self.state.pattern):  # already in the current observation
            return self.obs.team, self.obs.team_mask
        pv = torch.cat([self.state.p, self.state.v], dim=-1)
        kidx = self.tables.pattern_index(pattern.long())
        slots, mask, _ = core.team_slots(self.tables, kidx, pv, self.obs.neighbours)
        return core.team_obs(self.tables, self.obs.own, slots, kidx), mask

    def render(self, env_index: int = 0) -> np.ndarray:
        """An RGB frame ``[H, W, 3]`` uint8 of env ``env_index``."""
        from iamappo.env.draw import render_frame

        return render_frame(self.config, self.tables, self.state, self.obs.neighbours, env_index)

    def _check_action(self, action: torch.Tensor) -> None:
        b, n = self.num_envs, self.config.num_agents
        if not isinstance(action, torch.Tensor) or tuple(action.shape) != (b, n, 2):
            shape = tuple(action.shape) if isinstance(action, torch.Tensor) else type(action)
            raise ValueError(f"action: expected a tensor of shape {(b, n, 2)}, got {shape}")
        if not action.is_floating_point():
            raise ValueError(f"action: expected a floating-point tensor, got {action.dtype}")
        if not bool(torch.isfinite(action).all()):
            raise ValueError("action: contains NaN or inf; check the policy's outputs")

    def _check_pattern(self, pattern: torch.Tensor) -> None:
        b, n = self.num_envs, self.config.num_agents
        if not isinstance(pattern, torch.Tensor) or tuple(pattern.shape) != (b, n):
            shape = tuple(pattern.shape) if isinstance(pattern, torch.Tensor) else type(pattern)
            raise ValueError(f"pattern: expected a tensor of shape {(b, n)}, got {shape}")
        if pattern.is_floating_point() or pattern.dtype == torch.bool:
            raise ValueError(f"pattern: expected an integer tensor, got {pattern.dtype}")
        valid = (pattern.unsqueeze(-1) == self.tables.formations).any(-1)
        if not bool(valid.all()):
            bad = sorted(set(pattern[~valid].tolist()))
            raise ValueError(
                f"pattern: values {bad} are not formation sizes; allowed: {self.config.formations}"
            )
