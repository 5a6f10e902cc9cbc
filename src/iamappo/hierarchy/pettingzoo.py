"""The FMA task as a PettingZoo ``ParallelEnv`` (one episode, numpy in and out)."""

from __future__ import annotations

import functools
from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from iamappo.env.config import FMAConfig
from iamappo.env.core import EVENTS, TERMS, FMAState, Observation
from iamappo.env.fma import FMAEnv
from iamappo.hierarchy.rules import DivisionRule, make_rule


class FMAParallelEnv(ParallelEnv):
    """One FMA episode for agents ``agent_0 .. agent_{N-1}``.

    Each step the division rule picks every agent's pattern from the current state, and each agent
    observes h'_i, its own info and its teammates' under that pattern (``team_obs_dim`` floats).
    Actions are 2-D accelerations in Box(-1, 1). Every agent receives the shared reward R(t).
    The episode is truncated after T steps. ``infos[agent]`` holds the agent's pattern for the
    next step, its neighbour count, and after a step ``reward_terms`` (``"R"`` and each of
    ``iamappo.env.core.TERMS``) and ``events`` (each of ``iamappo.env.core.EVENTS``).

    PettingZoo's order, enforced: :meth:`reset` first (``step`` and ``state`` before it raise
    RuntimeError); once the episode ends ``agents`` is empty and ``step`` raises RuntimeError
    until the next ``reset``, while ``state`` and ``render`` show the ended episode's final
    state. Nothing resets behind the caller's back.

    Args:
        config: task parameters (default: the paper's).
        division: ``"central"`` (the paper's pi_f*), ``"random"``, a formation size (fixed),
            or a callable ``FMAEnv -> pattern [1, N]``.
        render_mode: ``None`` or ``"rgb_array"``.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "name": "iamappo_fma_v0",
        "render_modes": ["rgb_array"],
        "is_parallelizable": True,
    }

    def __init__(
        self,
        config: FMAConfig | None = None,
        division: str | int | DivisionRule = "central",
        render_mode: str | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}: expected None or 'rgb_array'")
        self.config = config or FMAConfig()
        self.division = make_rule(division)
        self.render_mode = render_mode
        self.possible_agents = [f"agent_{i}" for i in range(self.config.num_agents)]
        self.agents: list[str] = []
        self._env = FMAEnv(self.config, num_envs=1, device=device)
        self._started = False
        self._final: tuple[FMAState, Observation] | None = None  # where the episode ended
        self.state_space = spaces.Box(-np.inf, np.inf, (self.config.state_dim,), np.float32)

    @functools.cache  # noqa: B019 (PettingZoo wants the same object for an agent)
    def observation_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-np.inf, np.inf, (self.config.team_obs_dim,), np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        self._env.reset(seed)
        self._started, self._final = True, None
        self.agents = list(self.possible_agents)
        self._pattern = self.division(self._env)
        return self._observe(), self._infos(self._env.obs.neighbours[0].sum(-1), {})

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
        self._need_episode("step")
        if self._final is not None:
            raise RuntimeError(
                f"FMAParallelEnv.step: the episode ended (truncated after "
                f"episode_length={self.config.episode_length} steps); call reset() to start "
                "a new one"
            )
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions: no action for {missing}")
        action = torch.as_tensor(
            np.stack([np.asarray(actions[a], dtype=np.float32) for a in self.possible_agents]),
            device=self._env.device,
        ).unsqueeze(0)
        result = self._env.step(action, self._pattern)
        done = bool(result.done[0])
        reward = float(result.reward.total[0])
        terms = {"R": reward} | {name: float(result.reward.term(name)[0]) for name in TERMS}
        events = {name: int(getattr(result.events, name)[0]) for name in EVENTS}
        if done:
            obs = self._to_numpy(result.final_obs.team)
            self._final = (result.final_state, result.final_obs)
        else:
            self._pattern = self.division(self._env)
            obs = self._observe()
        agents = self.agents
        rewards = dict.fromkeys(agents, reward)
        terminated = {a: bool(result.terminated[0]) for a in agents}
        truncated = {a: bool(result.truncated[0]) for a in agents}
        infos = self._infos(result.neighbour_count[0], {"reward_terms": terms, "events": events})
        if done:
            self.agents = []
        return obs, rewards, terminated, truncated, infos

    def state(self) -> np.ndarray:
        """Global state s ``[4N + 4]``; after the episode ended, its final state."""
        self._need_episode("state")
        obs = self._env.obs if self._final is None else self._final[1]
        return obs.state[0].cpu().numpy()

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        self._need_episode("render")
        if self._final is not None:
            from iamappo.env.draw import render_frame

            state, obs = self._final
            return render_frame(self.config, self._env.tables, state, obs.neighbours)
        return self._env.render()

    def close(self) -> None:
        return None

    def _need_episode(self, what: str) -> None:
        if not self._started:
            raise RuntimeError(f"FMAParallelEnv.{what}: no episode yet: call reset() first")

    def _observe(self) -> dict[str, np.ndarray]:
        team, _ = self._env.observe_team(self._pattern)
        return self._to_numpy(team)

    def _to_numpy(self, team: torch.Tensor) -> dict[str, np.ndarray]:
        rows = team[0].detach().cpu().numpy().astype(np.float32)
        return {a: rows[i] for i, a in enumerate(self.possible_agents)}

    def _infos(self, neighbours: torch.Tensor, shared: dict[str, Any]) -> dict[str, dict]:
        pattern = self._pattern[0].tolist()
        count = neighbours.tolist()
        return {
            a: {"pattern": pattern[i], "neighbours": count[i], **shared}
            for i, a in enumerate(self.possible_agents)
        }
