"""The FMA task as a PettingZoo ``ParallelEnv`` (one episode, numpy in and out)."""

from __future__ import annotations

import functools
from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from iamappo.env.config import FMAConfig
from iamappo.env.fma import FMAEnv
from iamappo.hierarchy.rules import DivisionRule, make_rule


class FMAParallelEnv(ParallelEnv):
    """One FMA episode for agents ``agent_0 .. agent_{N-1}``.

    Each step the division rule picks every agent's pattern from the current state, and each agent
    observes h'_i, its own info and its teammates' under that pattern (``team_obs_dim`` floats).
    Actions are 2-D accelerations in Box(-1, 1). Every agent receives the shared reward R(t).
    The episode is truncated after T steps. ``infos[agent]`` holds the agent's pattern for the
    next step, its neighbour count and the step's reward terms and events.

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
        self.agents = list(self.possible_agents)
        self._pattern = self.division(self._env)
        return self._observe(), self._infos(self._env.obs.neighbours[0].sum(-1), {})

    def step(self, actions: dict[str, np.ndarray]) -> tuple[dict, dict, dict, dict, dict]:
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
        terms = {
            "R": reward,
            "R_f": float(result.reward.formation[0]),
            "R_a": float(result.reward.area[0]),
            "R_e": float(result.reward.evasion[0]),
            "R_at": float(result.reward.alternative[0]),
        }
        events = {
            "collisions": int(result.events.collisions[0]),
            "disconnections": int(result.events.disconnections[0]),
            "out_of_area": int(result.events.out_of_area[0]),
            "switches": int(result.events.switches[0]),
        }
        if done:
            obs = self._to_numpy(result.final_obs.team)
            self._last = (result.final_state, result.final_obs)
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
        """Global state s ``[4N + 4]``."""
        return self._env.obs.state[0].cpu().numpy()

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        if not self.agents and hasattr(self, "_last"):
            from iamappo.env.draw import render_frame

            state, obs = self._last
            return render_frame(self.config, self._env.tables, state, obs.neighbours)
        return self._env.render()

    def close(self) -> None:
        return None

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
