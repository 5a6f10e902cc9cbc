"""Stage ``distill``: the teachers distilled into one mixed-formation student pi_s (paper III-B).

Every teacher pi^c plays its own formation F_c with its mean action; each agent-step's pair
(h'_i, a_c) goes into the replay memory B, which keeps the newest Lambda pairs of each formation
(B = <(o_1, a_1), ..., (o_C, a_C)>_{x Lambda}). h'_i is already zero-padded to max(C) - 1 teammate
slots for every formation, so one student pi_s takes them all. pi_s (a GaussianActor with the
teachers' input layout, so it plugs into ``hierarchy.rollout.actor_policy`` and into MAPPO
fine-tuning) is fitted by the MSE of eq. (distillation update) between its mean and the
teacher's action. See docs/distillation.md.

``train`` writes, into its directory (``distill`` in a reproduce run)::

    artifact.json         the record (stage "distill", kind "actor"; config = DistillConfig,
                          upstream = the teachers "teacher8", "teacher4", info = held-out MSE)
    weights.safetensors   pi_s's state dict
    checkpoints/          the resumable run's checkpoints (per ``checkpoint_every`` epochs)
    metrics.csv           train and held-out loss per formation, one row per epoch
    tensorboard/          the same
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from iamappo.common.artifact import (
    WEIGHTS,
    Artifact,
    check_upstream,
    read_artifact,
    state_bytes,
    write_artifact,
)
from iamappo.common.config import ConfigBase
from iamappo.common.errors import CheckpointError, ConfigError, TrainingError
from iamappo.common.files import tensor_digest
from iamappo.common.networks import INPUTS, GaussianActor
from iamappo.common.run import Run, restore, snapshot
from iamappo.env.config import FMAConfig
from iamappo.env.fma import FMAEnv
from iamappo.hierarchy.rollout import (
    Policy,
    actions_by_pattern,
    actor_policy,
    evaluate_policy,
    rollout,
    summarise,
)
from iamappo.hierarchy.rules import fixed_rule, make_rule
from iamappo.stages import teacher
from iamappo.stages.teacher import TeacherDirs

STAGE = "distill"
BAR = 0.9
"""The student's mean R must be at least 90 % of its teacher's: R_s >= R_c / BAR (R <= 0)."""
COLLECTIONS = ("fixed", "central", "both")
"""Where the teachers fill the replay memory (:attr:`DistillConfig.collect`)."""


@dataclasses.dataclass(frozen=True)
class DistillConfig(ConfigBase):
    """Policy distillation, eq. (distillation update); defaults are those we ship."""

    episodes_per_teacher: int = 384
    """Episodes of T steps each teacher plays to fill the replay memory (see :attr:`collect`)."""
    collect: str = "fixed"
    """Where the teachers play while they fill the memory and the held-out pairs
    (:data:`COLLECTIONS`, :func:`fill_replay`): ``fixed``, each teacher in its own formation held
    by every agent (the paper); ``central``, all teachers together under the central rule, each
    agent-step kept for the teacher of the pattern it holds (the states of the hierarchy; the
    presets' F8 teacher is trained there, ``TeacherConfig.division="central"``); ``both``, half
    of the episodes each way, the fixed formations first."""
    holdout_episodes: int = 8
    """Further episodes per teacher (seed + 1), never trained on: the held-out loss."""
    num_envs: int = 64
    """B, episodes played in parallel while collecting."""
    capacity: int = 614_400
    """Lambda: pairs (h'_i, a_c) the replay memory keeps per formation, the newest (FIFO). One
    pair per agent-step: 384 episodes x 200 steps x 8 agents = 614,400."""
    noise: float = 1.0
    """Scale of the teachers' own action noise while they collect (0: mean actions, the
    paper's plain distillation; 1: their learned std). Labels are always their mean action;
    held-out episodes are played without noise."""
    epochs: int = 50
    """Passes over the replay memory."""
    dagger_rounds: int = 0
    """Rounds of the student's own states (DAgger; 0: the paper's distillation). Round r starts
    at epoch r x epochs // (rounds + 1): the student, acting with its mean, plays
    ``dagger_episodes`` episodes in each fixed formation and as many under the central rule;
    every agent-step is labelled with the mean action of the teacher of the pattern it holds,
    and the pairs join the training set for the remaining epochs."""
    dagger_episodes: int = 64
    """Episodes per round, per fixed formation and under the central rule."""
    batch_size: int = 1024
    """Pairs per gradient step, all formations mixed, drawn without replacement per epoch."""
    lr: float = 1e-3
    """Adam learning rate (constant)."""
    hidden_sizes: tuple[int, ...] | None = None
    """Hidden widths of pi_s; None: the teachers' (which must then agree)."""
    inputs: str | None = None
    """What pi_s computes on (``common.networks.INPUTS``); None: the teachers' (which must
    then agree)."""
    seed: int = 0
    """Seed of the collection envs (the held-out ones use seed + 1), the student's
    initialisation and the minibatch order."""
    device: str = "cpu"
    """Torch device of the teachers, the envs and the student."""
    checkpoint_every: int = 10
    """Epochs between checkpoints (the last epoch always saves)."""
    keep_checkpoints: int = 3
    """Checkpoints kept on disk."""

    def validate(self) -> None:
        self.need_seed()
        need = self.need
        for name in ("episodes_per_teacher", "holdout_episodes", "num_envs", "capacity"):
            need(getattr(self, name) >= 1, name, "must be >= 1")
        for name in ("epochs", "batch_size", "checkpoint_every", "keep_checkpoints"):
            need(getattr(self, name) >= 1, name, "must be >= 1")
        need(self.dagger_rounds >= 0, "dagger_rounds", "must be >= 0 (0: no DAgger)")
        need(
            self.dagger_rounds < self.epochs,
            "dagger_rounds",
            f"must be below epochs={self.epochs}: each round needs an epoch after it",
        )
        need(self.dagger_episodes >= 1, "dagger_episodes", "must be >= 1")
        need(self.lr > 0, "lr", "must be > 0")
        need(self.noise >= 0, "noise", "must be >= 0")
        need(self.collect in COLLECTIONS, "collect", f"must be one of {list(COLLECTIONS)}")
        for name in ("episodes_per_teacher", "holdout_episodes"):
            need(
                self.collect != "both" or getattr(self, name) >= 2,
                name,
                "must be >= 2 with collect='both' (half of them each way)",
            )
        need(
            self.hidden_sizes is None
            or (len(self.hidden_sizes) >= 1 and all(h >= 1 for h in self.hidden_sizes)),
            "hidden_sizes",
            "None (the teachers') or at least one layer, widths >= 1",
        )
        need(
            self.inputs is None or self.inputs in INPUTS,
            "inputs",
            f"None (the teachers') or one of {list(INPUTS)}",
        )


class ReplayMemory:
    """The newest ``capacity`` pairs (h'_i ``[obs_dim]``, a ``[act_dim]``), first in first out.

    :meth:`add` stores a batch ``[M, ...]`` with one scatter (no loop over samples); storage grows
    by doubling up to ``capacity``, then wraps around, overwriting the oldest pairs.
    """

    def __init__(
        self, capacity: int, obs_dim: int, act_dim: int = 2, device: str | torch.device = "cpu"
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity={capacity}: must be >= 1")
        self.capacity = capacity
        self.obs = torch.zeros((0, obs_dim), device=device)  # [storage, obs_dim]
        self.action = torch.zeros((0, act_dim), device=device)  # [storage, act_dim]
        self.added = 0  # pairs ever added

    def __len__(self) -> int:
        return min(self.added, self.capacity)

    def add(self, obs: torch.Tensor, action: torch.Tensor) -> None:
        """Append ``obs [M, obs_dim]`` and ``action [M, act_dim]``, dropping the oldest."""
        if obs.shape[0] != action.shape[0]:
            raise ValueError(f"obs has {obs.shape[0]} rows, action {action.shape[0]}")
        m = obs.shape[0]
        kept = min(m, self.capacity)
        self.added += m - kept  # a batch larger than the memory keeps only its newest rows
        self._reserve(min(self.added + kept, self.capacity))
        idx = (self.added + torch.arange(kept, device=self.obs.device)) % self.capacity
        self.obs[idx] = obs[m - kept :].to(self.obs)
        self.action[idx] = action[m - kept :].to(self.action)
        self.added += kept

    def contents(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(obs [len, obs_dim], action [len, act_dim])``, oldest first."""
        n = len(self)
        idx = (self.added - n + torch.arange(n, device=self.obs.device)) % self.capacity
        return self.obs[idx], self.action[idx]

    def _reserve(self, rows: int) -> None:
        size = self.obs.shape[0]
        if rows <= size:
            return
        # below capacity nothing has wrapped yet: rows [0, size) are the pairs in order
        size = min(self.capacity, max(rows, 2 * size))
        for name in ("obs", "action"):
            old = getattr(self, name)
            new = old.new_zeros((size, old.shape[1]))
            new[: old.shape[0]] = old
            setattr(self, name, new)


@dataclasses.dataclass(frozen=True)
class Teachers:
    """The loaded teachers pi^c, one per formation of their common env, in ``env.formations``
    order."""

    env: FMAConfig
    actors: dict[int, GaussianActor]  # by formation size c
    ids: dict[int, dict[str, Any]]  # Artifact.identity() of each, by c
    device: str

    def upstream(self) -> dict[str, dict[str, Any]]:
        """The identities by upstream name, ``{"teacher8": ..., "teacher4": ...}``."""
        return {f"teacher{c}": identity for c, identity in self.ids.items()}


def teachers_policy(teachers: Teachers) -> Policy:
    """The teachers acting together: every agent by the teacher of the pattern it holds, with
    its mean action (what pi_s is distilled to be)."""

    def acting(env: FMAEnv, pattern: torch.Tensor) -> torch.Tensor:
        return actions_by_pattern(teachers.actors, env.observe_team(pattern)[0], pattern)

    return acting


def load_teachers(teacher_dirs: TeacherDirs, device: str = "cpu") -> Teachers:
    """Load one teacher per formation of their common env; raise CheckpointError otherwise.

    Refused, with the directories named: a teacher recorded under another formation than its
    key, two teachers of one formation, teachers trained on different env configs, a formation
    of ``env.formations`` without a teacher.
    """
    if not teacher_dirs:
        raise CheckpointError("no teachers given: pass one teacher run directory per formation")
    loaded = teacher.load_each(teacher_dirs, device)
    (_, first, base), *others = loaded.values()
    for _, artifact, config in others:
        if config.env != base.env:
            fields = [
                f.name
                for f in dataclasses.fields(FMAConfig)
                if getattr(config.env, f.name) != getattr(base.env, f.name)
            ]
            raise CheckpointError(
                f"the teachers were trained on different env configs: {first.path} and "
                f"{artifact.path} "
                f"differ in {fields}; distil teachers of one env"
            )
    missing = [c for c in base.env.formations if c not in loaded]
    if missing:
        raise CheckpointError(
            f"no teacher for formation(s) {missing}: pass one teacher for each of "
            f"env.formations={base.env.formations}"
        )
    order = base.env.formations
    return Teachers(
        env=base.env,
        actors={c: loaded[c][0] for c in order},
        ids={c: loaded[c][1].identity() for c in order},
        device=device,
    )


def fill_replay(
    teachers: Teachers,
    episodes: int,
    capacity: int,
    num_envs: int = 64,
    seed: int = 0,
    noise: float = 0.0,
    collect: str = "fixed",
) -> dict[int, ReplayMemory]:
    """Fill one :class:`ReplayMemory` per formation c with the teachers' play.

    ``collect="fixed"``: each teacher c plays ``episodes`` whole episodes in fixed F_c.
    ``"central"``: the teachers play ``episodes`` episodes per teacher together under the central
    rule pi_f*, every agent by the teacher of the pattern it holds (:func:`teachers_policy`), and
    each agent-step goes to the memory of the pattern it holds: the hierarchy's states, where a
    teacher trained under the central rule (``TeacherConfig.division``) learned to act.
    ``"both"``: ``episodes - episodes // 2`` episodes per teacher as under ``"fixed"``, then
    ``episodes // 2`` per teacher as under ``"central"`` (each part's envs reseeded with
    ``seed``, the noise running on); a memory that overflows keeps its newest pairs, as always.
    Episodes run ``num_envs`` at a time, on h'_i = ``env.observe_team(pattern)[0]``; every
    agent-step stores (h'_i ``[obs_dim]``, the raw mean action ``[2]`` of its teacher). With
    ``noise = 0`` the teachers act with their mean; with ``noise > 0`` each agent acts with mean
    + noise x its teacher's learned std x N(0, 1) (their own exploration, scaled), so the memory
    also holds the states a slightly-off student drifts into, each labelled with the teacher's
    mean (DART). The envs and the noise are seeded with ``seed`` and run on across batches.
    Returns ``{c: memory}``.
    """
    if collect not in COLLECTIONS:
        raise ConfigError(f"collect={collect!r}: expected one of {list(COLLECTIONS)}")
    memories = {
        c: ReplayMemory(capacity, teachers.env.team_obs_dim, device=teachers.device)
        for c in teachers.actors
    }
    central = {"fixed": 0, "central": episodes, "both": episodes // 2}[collect]  # per teacher
    plays = [
        (fixed_rule(c), {c: actor}, episodes - central) for c, actor in teachers.actors.items()
    ]
    plays.append((make_rule("ce"), teachers.actors, central * len(teachers.actors)))
    plays = [play for play in plays if play[2] > 0]
    total = max(n for *_, n in plays)
    env = FMAEnv(teachers.env, num_envs=min(num_envs, total), device=teachers.device)
    generator = torch.Generator(teachers.device).manual_seed(seed)
    for rule, actors, n in plays:
        for start in range(0, n, env.num_envs):
            kept = min(env.num_envs, n - start)  # the last batch may need fewer envs
            policy = _recorder(actors, memories, kept, noise, generator)
            rollout(env, policy, rule, seed=seed if start == 0 else None)
    return memories


def _recorder(
    actors: Mapping[int, GaussianActor],
    memories: Mapping[int, ReplayMemory],
    envs: int,
    noise: float,
    generator: torch.Generator,
) -> Policy:
    """Every agent acting by the actor of the pattern it holds (with ``noise``), storing (h'_i,
    that actor's mean action) of the first ``envs`` envs in the memory of its pattern each
    step."""

    def recording(env: FMAEnv, pattern: torch.Tensor) -> torch.Tensor:
        obs = env.observe_team(pattern)[0]
        action = actions_by_pattern(actors, obs, pattern)
        for c in actors:
            held = pattern[:envs] == c
            memories[c].add(obs[:envs][held], action[:envs][held])
        if noise > 0:
            eps = torch.randn(action.shape, generator=generator, device=action.device)
            std = torch.zeros_like(action)
            for c, actor in actors.items():
                std = torch.where((pattern == c).unsqueeze(-1), actor.log_std.detach().exp(), std)
            action = action + noise * std * eps
        return action

    return recording


class StudentPairs:
    """The DAgger pairs (input, label) collected so far, and how many rounds they hold:
    (h'_i, a) here, (h_i, z_i) for pi_f's imitation. Checkpointed with the run (``state_dict`` /
    ``load_state_dict``) so a resumed run trains on the same data."""

    def __init__(self, obs_dim: int, device: str | torch.device, act_dim: int = 2) -> None:
        self.obs = torch.zeros((0, obs_dim), device=device)
        self.action = torch.zeros((0, act_dim), device=device)
        self.rounds = 0

    def add(self, obs: torch.Tensor, action: torch.Tensor) -> None:
        self.obs, self.action = torch.cat([self.obs, obs]), torch.cat([self.action, action])
        self.rounds += 1

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"obs": self.obs, "action": self.action, "rounds": torch.tensor(self.rounds)}

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        self.obs = state["obs"].to(self.obs.device)  # checkpoints load on the CPU
        self.action = state["action"].to(self.action.device)
        self.rounds = int(state["rounds"])


def dagger_starts(epochs: int, rounds: int) -> list[int]:
    """The epochs (0-based) before which each of ``rounds`` DAgger rounds collects: evenly
    spaced, the first after ``epochs // (rounds + 1)`` epochs on the initial data."""
    return [r * epochs // (rounds + 1) for r in range(1, rounds + 1)]


def student_states(
    teachers: Teachers, student: GaussianActor, episodes: int, num_envs: int, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """One DAgger round: ``(h'_i [M, obs_dim], a [M, 2])`` of the student acting with its mean
    in each fixed formation and under the central rule, ``episodes`` episodes each, every
    agent-step labelled with the mean action of the teacher of the pattern it holds."""
    env = FMAEnv(teachers.env, num_envs=min(num_envs, episodes), device=teachers.device)
    obs_parts: list[torch.Tensor] = []
    action_parts: list[torch.Tensor] = []
    act = actor_policy(student)

    def labelled(env: FMAEnv, pattern: torch.Tensor) -> torch.Tensor:
        h = env.observe_team(pattern)[0]
        obs_parts.append(h.flatten(0, 1))
        action_parts.append(actions_by_pattern(teachers.actors, h, pattern).flatten(0, 1))
        return act(env, pattern)

    rules = [fixed_rule(c) for c in teachers.actors] + [make_rule("ce")]
    for k, rule in enumerate(rules):
        for start in range(0, episodes, env.num_envs):
            kept = min(env.num_envs, episodes - start)
            before = len(obs_parts)
            rollout(env, labelled, rule, seed=seed + k if start == 0 else None)
            if kept < env.num_envs:  # the last batch may play more envs than it needs
                rows = kept * teachers.env.num_agents
                for i in range(before, len(obs_parts)):
                    obs_parts[i], action_parts[i] = obs_parts[i][:rows], action_parts[i][:rows]
    return torch.cat(obs_parts), torch.cat(action_parts)


def distillation_loss(student_mean: torch.Tensor, teacher_action: torch.Tensor) -> torch.Tensor:
    """eq. (distillation update): mean over pairs and action dims of (mu_s - clip(a_c))^2.

    The target is the teacher's mean clipped to the env's action box [-1, 1]: what the env
    executes (see docs/distillation.md). ``student_mean``, ``teacher_action``: ``[..., 2]``.
    """
    return ((student_mean - teacher_action.clamp(-1.0, 1.0)) ** 2).mean()


def train(
    config: DistillConfig,
    teacher_dirs: TeacherDirs,
    out_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
) -> Path:
    """Distil the teachers into pi_s; write its artifact (``artifact.json`` +
    ``weights.safetensors``).

    ``out_dir`` also holds ``checkpoints/`` (per ``checkpoint_every`` epochs), ``metrics.csv``
    and ``tensorboard/`` (train loss and held-out loss per formation, per epoch). A directory
    that holds a run is refused unless ``resume`` (TrainingError); resuming continues from its
    newest checkpoint bit-identically on CPU, after collecting the replay memory again from the
    seeded teachers: the run meta holds its sha256, so other data is refused like another
    configuration. Raises CheckpointError for unusable teachers or a resume under another
    configuration, TrainingError on a non-finite loss. Returns ``out_dir``.
    """
    out = Path(out_dir)
    Run.check_start(out, resume)  # before collecting: a refusal costs nothing
    teachers = load_teachers(teacher_dirs, config.device)
    hidden = tuple(_teachers_choice(config, teachers, "hidden_sizes"))
    inputs = _teachers_choice(config, teachers, "inputs")

    # collect: the replay memory B, and held-out pairs from other episodes
    replay = fill_replay(
        teachers,
        config.episodes_per_teacher,
        config.capacity,
        config.num_envs,
        config.seed,
        config.noise,
        config.collect,
    )
    # room for every agent-step of every held-out episode: under the central rule one pattern
    # may hold them all (storage grows with what is added, not with the capacity)
    env = teachers.env
    holdout_pairs = (
        config.holdout_episodes * len(teachers.actors) * env.episode_length * env.num_agents
    )
    holdout = fill_replay(
        teachers,
        config.holdout_episodes,
        holdout_pairs,
        config.num_envs,
        config.seed + 1,
        collect=config.collect,
    )
    for name, memories in (("replay memory", replay), ("held-out pairs", holdout)):
        empty = [c for c, memory in memories.items() if len(memory) == 0]
        if empty:  # possible under collect="central": the rule may never pick a pattern
            raise ConfigError(
                f"DistillConfig.collect={config.collect!r}: the {name} hold no agent-step of "
                f"F{empty}; collect more episodes (episodes_per_teacher, holdout_episodes) or "
                "use collect='fixed'"
            )
    obs, target = (torch.cat(x) for x in zip(*(m.contents() for m in replay.values()), strict=True))
    run_meta = {
        "stage": STAGE,
        "config": config,
        "env": teachers.env,
        "upstream": teachers.upstream(),
        "replay_sha256": tensor_digest(obs, target),
    }

    student = _new_student(teachers, hidden, inputs, obs, config.seed)
    optimizer = torch.optim.Adam(student.mean.parameters(), lr=config.lr)
    order_rng = torch.Generator("cpu").manual_seed(config.seed + 1)
    columns = ["loss/distill", "holdout/mse", *(f"holdout/mse_F{c}" for c in replay)]
    run = Run(
        out,
        run_meta,
        columns,
        config.epochs,
        resume=resume,
        progress=progress,
        desc="distil",
        unit="ep",
        checkpoint_every=config.checkpoint_every,
        keep_checkpoints=config.keep_checkpoints,
    )
    parts: dict[str, Any] = {"student": student, "optimizer": optimizer, "order_rng": order_rng}
    pairs = StudentPairs(obs.shape[-1], obs.device)
    if config.dagger_rounds:
        parts["dagger"] = pairs
    if run.restored is not None:
        restore(run.restored, parts)
    starts = dagger_starts(config.epochs, config.dagger_rounds)

    with run:
        # update: epochs of minibatch steps on the MSE of eq. (distillation update)
        while not run.finished:
            if pairs.rounds < config.dagger_rounds and run.step >= starts[pairs.rounds]:
                seed = config.seed + 1000 * (pairs.rounds + 1)  # never a collection seed above
                pairs.add(
                    *student_states(
                        teachers, student, config.dagger_episodes, config.num_envs, seed
                    )
                )
            data = (obs, target)
            if pairs.rounds:
                data = (torch.cat([obs, pairs.obs]), torch.cat([target, pairs.action]))
            loss = _epoch(student, optimizer, *data, config.batch_size, order_rng)
            metrics = {"loss/distill": loss, **_holdout_metrics(student, holdout)}
            run.advance(metrics, state=lambda: snapshot(parts), postfix={"loss": f"{loss:.2e}"})
    write_artifact(
        out,
        stage=STAGE,
        kind="actor",
        files={WEIGHTS: state_bytes(student)},
        config=config.to_dict(),
        upstream=teachers.upstream(),
        env=teachers.env.to_dict(),
        network=student.spec(),
        info=_holdout_metrics(student, holdout),
    )
    return out


def _teachers_choice(config: DistillConfig, teachers: Teachers, field: str) -> Any:
    """``config.<field>``, or where it is None the teachers' common network ``spec()[field]``."""
    if getattr(config, field) is not None:
        return getattr(config, field)
    values = {c: a.spec()[field] for c, a in teachers.actors.items()}
    if len({str(v) for v in values.values()}) > 1:
        raise ConfigError(
            f"DistillConfig.{field}=None: the teachers' {field} differ ({values}); set {field}"
        )
    return next(iter(values.values()))


def _new_student(
    teachers: Teachers, hidden: tuple[int, ...], inputs: str, obs: torch.Tensor, seed: int
) -> GaussianActor:
    """pi_s, seeded; input statistics of the replay memory; log std the teachers' mean.

    The MSE fits the mean only; the std is what MAPPO fine-tuning starts from.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        student = GaussianActor(
            teachers.env.team_obs_dim,
            2,
            hidden,
            init_log_std=0.0,
            inputs=inputs,
            id_dim=teachers.env.id_dim,
        )
    student = student.to(teachers.device)
    with torch.no_grad():
        student.log_std.copy_(torch.stack([a.log_std for a in teachers.actors.values()]).mean(0))
    student.obs_norm.update(student.features(obs))
    return student


def _epoch(
    student: GaussianActor,
    optimizer: torch.optim.Optimizer,
    obs: torch.Tensor,
    target: torch.Tensor,
    batch_size: int,
    order_rng: torch.Generator,
) -> float:
    """One pass over the pairs in random minibatches; the mean loss of the pass."""
    n = obs.shape[0]
    order = torch.randperm(n, generator=order_rng).to(obs.device)
    with torch.no_grad():  # obs_norm is frozen within a pass: the input is computed once
        inputs = student.prepare(obs)
    total = 0.0
    for start in range(0, n, batch_size):
        idx = order[start : start + batch_size]
        # index_select: inputs[idx], several times faster on CPU
        loss = distillation_loss(
            student.head(inputs.index_select(0, idx)), target.index_select(0, idx)
        )
        if not torch.isfinite(loss):
            raise TrainingError(f"non-finite distillation loss {loss.item()}: lower lr")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        total += loss.item() * idx.shape[0]
    return total / n


def _holdout_metrics(student: GaussianActor, holdout: dict[int, ReplayMemory]) -> dict[str, float]:
    """Distillation loss on the held-out pairs: overall and per formation."""
    losses = {}
    with torch.no_grad():
        for c, memory in holdout.items():
            obs, action = memory.contents()
            losses[c] = float(distillation_loss(student(obs), action))
    sizes = {c: len(m) for c, m in holdout.items()}
    overall = sum(losses[c] * sizes[c] for c in losses) / sum(sizes.values())
    return {"holdout/mse": overall, **{f"holdout/mse_F{c}": v for c, v in losses.items()}}


def load(
    run_dir: str | Path, teacher_dirs: TeacherDirs | None = None, device: str = "cpu"
) -> tuple[GaussianActor, Artifact]:
    """(pi_s on ``device``, its record) from a distill run directory; never executes code.

    ``record.config`` is the DistillConfig dict, ``record.info`` the held-out MSE. With
    ``teacher_dirs``, raise CheckpointError unless they are exactly the teachers it was
    distilled from (same formations, same files by sha256).
    """
    artifact = read_artifact(run_dir, stage=STAGE, kind="actor")
    actor = artifact.module(GaussianActor, device)
    obs_dim = FMAConfig.from_dict(artifact.env or {}).team_obs_dim
    if actor.spec()["obs_dim"] != obs_dim:
        raise CheckpointError(
            f"{artifact.path} contradicts itself: its env gives h'_i {obs_dim} floats, its "
            f"network takes {actor.spec()['obs_dim']}; distil again"
        )
    if teacher_dirs is not None:
        given = load_teachers(teacher_dirs, device)
        recorded = artifact.upstream
        if sorted(recorded) != sorted(given.upstream()):
            raise CheckpointError(
                f"{run_dir} was distilled from teachers {sorted(recorded)}, given teachers "
                f"{sorted(given.upstream())}; pass the recorded ones"
            )
        for c, actual in given.ids.items():
            check_upstream(recorded[f"teacher{c}"], actual, what=f"teacher F{c}")
    return actor, artifact


def evaluate(
    run_dir: str | Path,
    teacher_dirs: TeacherDirs,
    episodes: int = 600,
    seed: int = 12345,
    device: str = "cpu",
) -> dict[int, dict[str, Any]]:
    """Per formation c: pi_s against teacher c on the same ``episodes`` seeded episodes.

    Returns ``{c: {"action_mse", "teacher", "student", "penalty_ratio", "meets_bar"}}``:
    ``action_mse`` is the distillation loss of pi_s on the states teacher c visits while it plays
    (held out: ``seed`` must differ from the training seeds); ``teacher`` and ``student`` are
    :func:`~iamappo.hierarchy.rollout.summarise` of each playing fixed F_c with its mean action;
    ``penalty_ratio`` = R_s / R_c (R <= 0, so the student's penalty as a multiple of the
    teacher's; NaN if R_c = 0); ``meets_bar``: R_s >= R_c / 0.9, i.e. the student's penalty is at
    most 1/0.9 of the teacher's ("R_s is >= 90 % of R_c").
    """
    student, artifact = load(run_dir, teacher_dirs, device)
    config = DistillConfig.from_dict(artifact.config)
    if seed in (config.seed, config.seed + 1):
        raise ConfigError(
            f"seed={seed}: the student was trained on episodes of seeds {config.seed} and "
            f"{config.seed + 1}; evaluate on another seed"
        )
    teachers = load_teachers(teacher_dirs, device)
    results: dict[int, dict[str, Any]] = {}
    for c, actor in teachers.actors.items():
        rule = fixed_rule(c)
        policy, losses = _probe(actor_policy(actor), student)
        env = FMAEnv(teachers.env, num_envs=episodes, device=device, seed=seed)
        teacher_summary = summarise(rollout(env, policy, rule, seed=seed))
        student_summary = evaluate_policy(
            teachers.env, actor_policy(student), rule, episodes, seed, device
        )
        r_c, r_s = teacher_summary["R"], student_summary["R"]
        results[c] = {
            "action_mse": float(torch.stack(losses).mean()),
            "teacher": teacher_summary,
            "student": student_summary,
            "penalty_ratio": r_s / r_c if r_c != 0 else float("nan"),
            "meets_bar": r_s >= r_c / BAR,
        }
    return results


def _probe(policy: Policy, student: GaussianActor) -> tuple[Policy, list[torch.Tensor]]:
    """``policy``, also recording each step's distillation loss of ``student`` on its states."""
    losses: list[torch.Tensor] = []

    def probing(env: FMAEnv, pattern: torch.Tensor) -> torch.Tensor:
        action = policy(env, pattern)
        with torch.no_grad():
            losses.append(distillation_loss(student(env.observe_team(pattern)[0]), action))
        return action

    return probing, losses
