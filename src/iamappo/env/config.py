"""Configuration of the FMA (Formation, Monitoring, pursuit Avoidance) task."""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import typing
from typing import Any

from iamappo.common.config import ConfigBase
from iamappo.common.errors import ConfigError
from iamappo.env.adversary import ADVERSARY_POLICIES

Team = tuple[int, ...]

TEAMMATE_ORDERS = ("index", "nested")
"""The layouts of pi_s's teammate slots (:attr:`FMAConfig.teammate_order`)."""

MAX_AGENTS = 4096
"""The largest swarm: pairwise terms are [B, N, N] tensors, so N = 4096 is 64 MB per env in
float32, and a larger count in an override or a record is a typo (10**30 overflowed in
validation)."""
MAX_MAGNITUDE = 1e12
"""Largest magnitude accepted for any number of the task, in its SI unit (m, m/s, s, kg, N,
reward per agent-step), and for two derived ones: the per-step velocity change at full thrust
and the distance an episode can cover. The task's own values lie in 1e-3..1e2. The env runs in
float32, where squares of lengths and speeds overflow to inf beyond about 1.8e19: the speed
clip then divides by an infinite speed and the agents freeze (``accel_gain=1e21`` did that),
and distances and penalties become inf or NaN. 1e12 keeps every square and every sum over
agents of one step below 1e30, far from float32's 3.4e38, and refuses nothing a task needs."""


def _default_teams() -> tuple[tuple[Team, ...], ...]:
    return ((tuple(range(8)),), ((0, 1, 2, 3), (4, 5, 6, 7)))


@dataclasses.dataclass(frozen=True)
class FMAConfig(ConfigBase):
    """Every parameter of the FMA task. Defaults: the paper's Table II, else docs/assumptions.md.

    Per-formation fields (``max_speeds``, ``division_intervals``, ``template_radii``, ``teams``)
    are aligned with ``formations``: entry k belongs to formation size ``formations[k]``.
    """

    num_agents: int = 8
    """N, the number of agents in the swarm."""
    formations: tuple[int, ...] = (8, 4)
    """C, the formation sizes: formation c splits the swarm into N/c groups of c agents."""
    teams: tuple[tuple[Team, ...], ...] = dataclasses.field(default_factory=_default_teams)
    """Teammate matrix M^C: for each formation, a partition of the agent indices into groups."""
    teammate_order: str = "index"
    """Order of the teammate slots in pi_s's observation h'_i: ``index``, the order of i's
    team in ``teams`` (by agent index with the default teams); ``nested``, the teammates that
    share i's smallest group first, then those of the next smallest, ..., each kept in team
    order. With the default formations (8, 4) the first three F8 slots are then i's F4 team
    for every agent (see docs/assumptions.md, "teammate slots"). Only the layout changes:
    the slots hold the same teammates. The presets use ``nested``; ``index`` stays the default
    so that a record written before this field existed loads as what it was."""
    agent_id: bool = False
    """Whether pi_s's observation h'_i ends with the one-hot of the agent's index i over the N
    agents (on-policy MAPPO's ``use_agent_id``). Agents that share pi_s and observe the same,
    as the members of a group gathered into one point do, can then act differently. A labelled
    variant (docs/assumptions.md, "agent identity"): the paper's h'_i has none, and pi_f's
    o_i never does."""
    agent_slot: bool = False
    """Whether h'_i ends with the agent's slot: the vertex of its formation's template that is
    its own (its rank in its team, the slot the scripted controller pulls it to), an offset
    ``(x, y)`` in m from its group's centre. A form of agent identity that a policy can read
    as a place to stand (docs/assumptions.md, "agent slot in h'_i"); a labelled variant, like
    :attr:`agent_id`, and after it when both are on."""
    comm_range: float = 2.0
    """delta_com (m): j is a neighbour of i iff ||p_i - p_j|| < comm_range."""
    target_radius: float = 8.0
    """r_T (m): radius of the target area, a disc at the origin."""
    episode_length: int = 200
    """T: steps per episode; the episode is truncated (never terminated) after T steps."""
    max_speeds: tuple[float, ...] = (0.5, 1.2)
    """Max speed (m/s) of an agent in each formation: v_unite for F8, v_split for F4."""
    adversary_speed: float = 0.6
    """v_adversary (m/s)."""
    adversary_policy: str = "chase_center"
    """Name of a registered adversary policy (``iamappo.env.ADVERSARY_POLICIES``)."""
    division_intervals: tuple[tuple[float, float], ...] = ((2.8, math.inf), (0.0, 2.8))
    """delta_safe^c = [min, max) (m) of the central division rule, eq. (central control)."""
    evasion_radius: float = 1.8
    """delta_safe (m) of the evasion reward: agent i collides iff ||p_i - p_e|| < evasion_radius."""
    k_f: float = 1.0
    """Formation penalty coefficient, eq. (rform)."""
    k_a: float = 0.3
    """Target-area penalty coefficient."""
    k_e: float = 20.0
    """Evasion penalty per colliding agent, eq. (reward sum)."""
    phi_f: float = 0.75
    """Formation tolerance varphi_f (m): Hausdorff errors below it cost nothing."""
    alpha: float = 0.5
    """Exponent rate (1/m) of the target-area penalty k_a * exp(alpha * ||p_i||)."""
    phi_m: float = 100.0
    """Cap on each agent's target-area penalty (our reading of the paper's undefined varphi_m)."""
    template_radii: tuple[float, ...] = (0.9, 0.7)
    """Circumradius (m) of each formation's template, a regular c-gon centred at the origin."""
    dt: float = 0.1
    """Integration step (s): one physics substep."""
    substeps: int = 10
    """Physics substeps per env step, the action held for all of them; a step lasts
    ``substeps * dt`` s (:attr:`step_seconds`). 1 is MPE's step (task ``mpe-0.1s``); 10 makes
    the one-second step of task ``v2`` (:data:`TASKS`)."""
    damping: float = 0.25
    """MPE velocity damping per substep."""
    mass: float = 1.0
    """Agent mass (kg)."""
    accel_gain: float = 4.0
    """Force (N) per unit action per axis (m/s^2 at mass 1); actions are clipped to [-1, 1]."""
    contacts: bool = False
    """Whether agents push each other with MPE's soft contact force."""
    agent_radius: float = 0.05
    """Agent radius (m), used only with ``contacts``."""
    contact_force: float = 100.0
    """MPE contact force scale (N), used only with ``contacts``."""
    contact_margin: float = 1e-3
    """MPE contact softness (m), used only with ``contacts``."""
    initial_formation: int = 8
    """Pattern every agent holds at reset."""
    init_center_radius: float = 1.0
    """The swarm centre starts uniformly in a disc of this radius (m) at the origin."""
    init_jitter: float = 0.1
    """Std (m) of Gaussian noise on each agent's initial slot of the F_N template."""
    adversary_init_distance: tuple[float, float] = (5.0, 7.0)
    """The adversary starts at a uniform angle, [min, max) metres from the swarm centre."""

    @property
    def step_seconds(self) -> float:
        """Duration (s) of one env step: ``substeps * dt``."""
        return self.substeps * self.dt

    @classmethod
    def task(cls, name: str, **changes: Any) -> FMAConfig:
        """The named task of :data:`TASKS` (e.g. ``"v2"``, ``"mpe-0.1s"``), with ``changes``."""
        if name not in TASKS:
            raise ConfigError(f"task {name!r}: expected one of {sorted(TASKS)}")
        return cls(**{**TASKS[name], **changes})

    @property
    def task_name(self) -> str | None:
        """The name of the :data:`TASKS` reading this config follows (its step, evasion radius
        and templates), or None for a config of its own."""
        for name, changes in TASKS.items():
            base = FMAConfig(**changes)
            if all(getattr(self, key) == getattr(base, key) for key in TASK_FIELDS):
                return name
        return None

    # ---- derived sizes ----
    @property
    def num_formations(self) -> int:
        return len(self.formations)

    @property
    def max_teammates(self) -> int:
        """Teammate slots in the pi_s observation: max(C) - 1."""
        return max(self.formations) - 1

    @property
    def own_obs_dim(self) -> int:
        """o_i^- = [p_i, v_i, p_e] (the layout constants live in :mod:`iamappo.env.core`)."""
        from iamappo.env.core import OWN_DIM  # core imports this module: import at call time

        return OWN_DIM

    @property
    def local_obs_dim(self) -> int:
        """o_i = [o_i^-, (p_j, v_j) for every other agent j], zeroed where j is out of range."""
        from iamappo.env.core import SLOT_DIM

        return self.own_obs_dim + SLOT_DIM * (self.num_agents - 1)

    @property
    def team_obs_dim(self) -> int:
        """h'_i = [o_i^-, (p_j, v_j) for each teammate], zero-padded to ``max_teammates`` slots,
        then :attr:`id_dim` floats."""
        from iamappo.env.core import SLOT_DIM

        return self.own_obs_dim + SLOT_DIM * self.max_teammates + self.id_dim

    @property
    def id_dim(self) -> int:
        """The floats of h'_i's agent identity: N with :attr:`agent_id`, plus 2 with
        :attr:`agent_slot`."""
        return self.num_agents * self.agent_id + 2 * self.agent_slot

    @property
    def state_dim(self) -> int:
        """s = [(p_i, v_i) for every agent, p_e, v_e]."""
        return 4 * self.num_agents + 4

    def formation_index(self, size: int) -> int:
        """Index k of formation size ``size`` in ``formations``."""
        if size not in self.formations:
            raise ConfigError(f"formation {size} is not in formations={self.formations}")
        return self.formations.index(size)

    # ---- validation ----
    def validate(self) -> None:
        """Value checks; the types (ints, floats, nested tuples) are checked by ConfigBase."""
        need = self.need
        need(
            2 <= self.num_agents <= MAX_AGENTS,
            "num_agents",
            f"the task needs a swarm of 2..{MAX_AGENTS} agents (env.config.MAX_AGENTS)",
        )
        need(1 <= self.substeps <= 1000, "substeps", "must be in 1..1000")
        need(len(self.formations) >= 1, "formations", "must list at least one formation size")
        need(
            len(set(self.formations)) == len(self.formations),
            "formations",
            "each formation size may appear once",
        )
        for c in self.formations:
            need(
                1 <= c <= self.num_agents and self.num_agents % c == 0,
                "formations",
                f"each size must divide num_agents={self.num_agents} (got {c})",
            )
        need(
            max(self.formations) >= 2,
            "formations",
            "at least one formation must group 2 or more agents (pi_s observes teammates)",
        )
        per_formation = ("max_speeds", "division_intervals", "template_radii", "teams")
        for name in per_formation:
            need(
                len(getattr(self, name)) == len(self.formations),
                name,
                f"needs one entry per formation in formations={self.formations}",
            )
        for k, (c, groups) in enumerate(zip(self.formations, self.teams, strict=True)):
            members = sorted(a for g in groups for a in g)
            need(
                members == list(range(self.num_agents)) and all(len(g) == c for g in groups),
                "teams",
                f"entry {k} must partition agents 0..{self.num_agents - 1} into groups of {c}",
            )
        need(
            self.teammate_order in TEAMMATE_ORDERS,
            "teammate_order",
            f"must be one of {list(TEAMMATE_ORDERS)}",
        )
        self._check_finite()
        for name in ("comm_range", "target_radius", "adversary_speed", "dt", "mass"):
            need(getattr(self, name) > 0, name, "must be > 0")
        for name in ("evasion_radius", "k_f", "k_a", "k_e", "phi_f", "phi_m", "alpha"):
            need(getattr(self, name) >= 0, name, "must be >= 0")
        need(self.accel_gain > 0, "accel_gain", "must be > 0 (agents must be able to move)")
        for name in ("init_center_radius", "init_jitter", "agent_radius"):
            need(getattr(self, name) >= 0, name, "must be >= 0")
        for name in ("contact_force", "contact_margin"):
            need(getattr(self, name) > 0, name, "must be > 0")
        need(0 <= self.damping < 1, "damping", "must be in [0, 1)")
        need(self.episode_length >= 1, "episode_length", "must be >= 1")
        need(all(v > 0 for v in self.max_speeds), "max_speeds", "every speed must be > 0")
        need(all(r >= 0 for r in self.template_radii), "template_radii", "radii must be >= 0")
        need(
            self.adversary_policy in ADVERSARY_POLICIES,
            "adversary_policy",
            f"must be one of {sorted(ADVERSARY_POLICIES)} (or register one with "
            "iamappo.env.register_adversary)",
        )
        need(
            self.initial_formation in self.formations,
            "initial_formation",
            f"must be one of formations={self.formations}",
        )
        lo, hi = self.adversary_init_distance
        need(0 <= lo < hi, "adversary_init_distance", "must be [min, max) with 0 <= min < max")
        intervals = sorted(self.division_intervals)
        need(
            all(iv[0] < iv[1] for iv in intervals)
            and intervals[0][0] == 0
            and intervals[-1][1] == math.inf
            and all(a[1] == b[0] for a, b in itertools.pairwise(intervals)),
            "division_intervals",
            "the [min, max) intervals must tile [0, inf) without gaps or overlaps",
        )
        self._check_products()

    def _check_finite(self) -> None:
        """Every number (but ``division_intervals``, whose top is inf and which its tiling
        check covers) is finite and within :data:`MAX_MAGNITUDE`."""
        limit = f"must be finite, of magnitude <= {MAX_MAGNITUDE:g} (env.config.MAX_MAGNITUDE)"
        for name in _number_fields():
            values = getattr(self, name)
            values = values if isinstance(values, tuple) else (values,)
            self.need(all(abs(x) <= MAX_MAGNITUDE for x in values), name, limit)

    def _check_products(self) -> None:
        """The velocity change at full thrust and the distance one episode can cover are
        within :data:`MAX_MAGNITUDE` (signs are checked before: dt, mass, speeds > 0)."""
        push = self.accel_gain  # the largest force on an agent (N); contacts add theirs
        named = ["accel_gain", "dt", "mass"]
        if self.contacts:  # MPE's soft push peaks at 2 r + margin ln 2 per other agent
            overlap = 2 * self.agent_radius + self.contact_margin * math.log(2)
            push += (self.num_agents - 1) * self.contact_force * overlap
            named += ["contact_force", "agent_radius", "contact_margin"]
        change = push * self.dt / self.mass
        if not change <= MAX_MAGNITUDE:
            raise ConfigError(
                f"{self._values(named)}: the velocity change at full thrust, force * dt / mass "
                f"= {change:.3g} m/s per step, must be <= {MAX_MAGNITUDE:g}: beyond ~1e19 "
                "float32 overflows in the speed clip and the agents freeze"
            )
        reach = (
            self.episode_length * self.step_seconds * max(*self.max_speeds, self.adversary_speed)
        )
        if not reach <= MAX_MAGNITUDE:
            raise ConfigError(
                f"{self._values(['episode_length', 'substeps', 'dt', 'max_speeds'])}: "
                f"an episode can cover episode_length * substeps * dt * top speed = {reach:.3g} "
                f"m, which must be <= {MAX_MAGNITUDE:g}: beyond ~1e19 m float32 squared "
                "distances overflow"
            )

    def _values(self, names: list[str]) -> str:
        """``FMAConfig.a=1, b=2``: the fields a derived bound is computed from."""
        return "FMAConfig." + ", ".join(f"{n}={getattr(self, n)!r}" for n in names)


@functools.cache
def _number_fields() -> tuple[str, ...]:
    """Fields of :class:`FMAConfig` that hold floats or tuples of floats."""
    numbers = (float, tuple[float, ...], tuple[float, float])
    return tuple(n for n, hint in typing.get_type_hints(FMAConfig).items() if hint in numbers)


TASKS: dict[str, dict[str, Any]] = {
    "v2": {},
    "mpe-0.1s": {"substeps": 1, "evasion_radius": 1.2, "template_radii": (1.0, 0.7)},
}
"""Named readings of the task, as changes to :class:`FMAConfig`'s defaults.

``v2`` (the defaults): a one-second step of 10 physics substeps, so that the paper's
gamma = 0.8 looks about 5 s ahead; delta_safe 1.8 m and F8 0.9 m, so that an F8
stretched by phi_f cannot enclose the pursuer (0.9 + 0.75 < 1.8) while its agents are still
clear when the central rule splits at 2.8 m (0.9 + 1.8 < 2.8). ``mpe-0.1s``: the first
reading, kept for comparison: one 0.1 s MPE step per env step, delta_safe 1.2 m, F8 of
circumradius 1.0 m. See docs/assumptions.md.
"""

TASK_FIELDS = ("substeps", "evasion_radius", "template_radii")
"""The fields a named task of :data:`TASKS` sets."""


def task_overrides(name: str) -> dict[str, Any]:
    """``{"env.FIELD": value}`` for the fields that task ``name`` sets, for a stage config or a
    preset (``Preset.override``); ConfigError naming the valid tasks otherwise."""
    config = FMAConfig.task(name)
    return {f"env.{key}": getattr(config, key) for key in TASK_FIELDS}
