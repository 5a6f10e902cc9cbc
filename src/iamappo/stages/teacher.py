"""Stage ``teacher``: one MAPPO teacher pi^c per formation, trained with every agent pinned to c.

``train`` writes, into its directory (``teacher8``, ``teacher4`` in a reproduce run)::

    artifact.json         the record (stage "teacher", kind "actor"; config = TeacherConfig)
    weights.safetensors   the actor's state dict (weights, log std, input statistics)
    checkpoints/          the resumable run's checkpoints
    metrics.csv           one row per MAPPO iteration (also in tensorboard/)
    tensorboard/
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from iamappo.common.artifact import (
    RECORD,
    WEIGHTS,
    Artifact,
    read_artifact,
    state_bytes,
    write_artifact,
)
from iamappo.common.config import ConfigBase
from iamappo.common.errors import CheckpointError, ConfigError
from iamappo.common.networks import GaussianActor
from iamappo.env.config import FMAConfig
from iamappo.hierarchy.rollout import (
    SELECT_SEED,
    actions_by_pattern,
    actor_policy,
    evaluate_policy,
    heuristic_policy,
    random_policy,
    selection_score,
)
from iamappo.hierarchy.rules import fixed_rule, make_rule
from iamappo.hierarchy.starts import StatePool, scripted_pool
from iamappo.mappo.config import MAPPOConfig
from iamappo.mappo.trainer import REWARDS, PartnerFn, Task
from iamappo.mappo.trainer import train as train_mappo

STAGE = "teacher"

DIVISIONS = ("fixed", "central")
"""Who holds which pattern in a teacher's training episodes (:attr:`TeacherConfig.division`)."""

STARTS = ("task", "scripted")
"""Where a teacher's training episodes may begin (:attr:`TeacherConfig.starts`)."""

POOL_EPISODES = 256
"""Episodes of the scripted controller recorded for ``starts="scripted"``: 256 x T states."""

POOL_SEED = 1_000_003
"""Added to the teacher's seed for the pool's episodes: never a training or evaluation seed."""

TeacherDirs = Mapping[int, str | Path] | Sequence[str | Path]
"""Teacher run directories, by formation size c or as a list (each record gives its c)."""


@dataclasses.dataclass(frozen=True)
class TeacherConfig(ConfigBase):
    """A teacher run: its formation, the task and the trainer's hyperparameters."""

    formation: int = 8
    """Formation size c every agent holds (a size in ``env.formations``)."""
    reward: str = "R"
    """What the teacher maximises: the paper's ``R``; ``R+split``, R plus each agent's share
    of the R_f its groups in the smaller formations would have on the same positions (an F8
    teacher rewarded for keeping each F4 team together, best with
    ``env.teammate_order="nested"``, under which every agent knows its F4 team; see
    docs/assumptions.md, "teachers' reward"; the presets' F8 teacher); ``R+R_at``, R plus the
    pull of the groups' centres together (measured for the F4 teacher, not used); or one term
    alone (``R_f``, ``R_a``, ``R_e``) to check that each part of the task is learnable by
    itself."""
    starts: str = "task"
    """Where its training episodes begin: ``task``, the task's own initial states (the
    paper); ``scripted``, a share ``start_share`` of them from the states the scripted
    controller visits under the central rule (:func:`~iamappo.hierarchy.starts.scripted_pool`),
    so the teacher also plays the states a division rule hands it: the split with the pursuer
    near, the squares to re-unite. Evaluation always starts on the task's own states."""
    start_share: float = 0.5
    """The share of training episodes that start from the pool (``starts="scripted"``)."""
    division: str = "fixed"
    """Who holds which pattern in its training episodes: ``fixed``, every agent pinned to
    ``formation`` (the paper); ``central``, the central rule decides, the teacher plays and
    learns the agent-steps in ``formation``, and the other formations' teachers (its
    *partners*, trained before it) play the rest, so it learns its part of the hierarchy it
    will be distilled for: an F8 teacher that holds the octagon tight while the rule will split
    it, and re-unites the squares its F4 partner leaves (the presets' F8 teacher)."""
    env: FMAConfig = dataclasses.field(default_factory=FMAConfig)
    """The environment the teacher is trained in."""
    mappo: MAPPOConfig = dataclasses.field(default_factory=MAPPOConfig)
    """The trainer's hyperparameters."""
    select_every: int = 0
    """Before the first iteration, every this many, and after the last, score the teacher on
    ``select_episodes`` episodes of its own task (its division, with its partners under
    ``central``; R(t), mean actions; from the task's own initial states; seeds
    :data:`~iamappo.hierarchy.rollout.SELECT_SEED` + ``mappo.seed``, never an evaluation's) and
    keep the best-scoring iterate as the artifact; its record's ``info.selected`` says which.
    0: the last iterate, as trained."""
    select_episodes: int = 64
    """Episodes of each score of ``select_every``."""

    def validate(self) -> None:
        self.need(self.reward in REWARDS, "reward", f"must be one of {sorted(REWARDS)}")
        self.need(self.starts in STARTS, "starts", f"must be one of {list(STARTS)}")
        self.need(0.0 <= self.start_share <= 1.0, "start_share", "must be in [0, 1]")
        self.need(self.division in DIVISIONS, "division", f"must be one of {list(DIVISIONS)}")
        self.need(self.select_every >= 0, "select_every", "must be >= 0 (0: no selection)")
        self.need(self.select_episodes >= 1, "select_episodes", "must be >= 1")
        self.need(
            self.formation in self.env.formations,
            "formation",
            f"must be one of env.formations={self.env.formations}",
        )


def train(
    config: TeacherConfig,
    out_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    partners: TeacherDirs | None = None,
) -> Path:
    """Train teacher pi^c; write its artifact (``artifact.json`` + ``weights.safetensors``).

    ``out_dir`` also holds ``checkpoints/``, ``metrics.csv`` and ``tensorboard/``. A directory
    that holds a run is refused unless ``resume`` (TrainingError); resuming continues from the
    newest checkpoint bit-identically on CPU. Returns ``out_dir``.

    ``partners``: with ``division="central"``, the run directory of a teacher for each other
    formation of ``env`` (by formation size, or a list keyed by each record's formation),
    recorded as the run's upstream (``teacherC``); refused (ConfigError) when one is missing,
    of another formation or another env, and with ``division="fixed"``.
    """
    out = Path(out_dir)
    if config.division == "fixed":
        if partners:
            raise ConfigError(
                "partners are given, but division='fixed' pins every agent to the teacher's "
                "formation: pass division=central, or no partners"
            )
        division, partner, upstream = fixed_rule(config.formation), None, {}
    else:
        division, (partner, upstream) = make_rule("ce"), _partner(config, partners or {})
    select = _selection(config, partners) if config.select_every else None
    task = Task(
        division=division,
        reward=REWARDS[config.reward],
        starts=training_starts(config),
        partner=partner,
    )
    meta = {"stage": STAGE, "config": config, "upstream": upstream}
    learner = train_mappo(
        config.env,
        config.mappo,
        task,
        out,
        run_meta=meta,
        resume=resume,
        progress=progress,
        select=select,
        select_every=config.select_every,
    )
    write_artifact(
        out,
        stage=STAGE,
        kind="actor",
        files={WEIGHTS: state_bytes(learner.actor)},
        config=config.to_dict(),
        upstream=upstream,
        env=config.env.to_dict(),
        network=learner.actor.spec(),
        info=None if learner.selected is None else {"selected": learner.selected},
    )
    return out


def _selection(
    config: TeacherConfig, partners: TeacherDirs | None
) -> Callable[[GaussianActor], float]:
    """The teacher's selection score (``select_every``): its division and partners of their
    own, so that the training's are left as they are."""
    seed = SELECT_SEED + config.mappo.seed
    device = config.mappo.device
    if config.division == "fixed":
        rule, actors = fixed_rule(config.formation), None
    else:
        rule = make_rule("ce")
        actors = {c: actor for c, (actor, _, _) in load_each(partners or {}, device).items()}
    return selection_score(
        config.env, rule, config.select_episodes, seed, device, actors, config.formation
    )


def _partner(config: TeacherConfig, given: TeacherDirs) -> tuple[PartnerFn, dict[str, Any]]:
    """The partner policy of a ``division="central"`` teacher (every agent outside its
    formation by the teacher of the pattern it holds) and the partners' identities."""
    loaded = load_each(given, config.mappo.device)
    for c, (_, artifact, trained) in loaded.items():
        if trained.env != config.env:
            raise ConfigError(
                f"partner {artifact.path} was trained on another env; the F{c} partner must be "
                f"a teacher of F{c} trained on this teacher's env"
            )
    others = [c for c in config.env.formations if c != config.formation]
    if sorted(loaded) != sorted(others):
        raise ConfigError(
            f"division='central' needs a partner teacher for each formation {others} (the "
            f"agents the central rule puts there); got {sorted(loaded)}: pass --partner DIR "
            "for each"
        )
    actors = {c: actor for c, (actor, _, _) in loaded.items()}

    def partner(h: torch.Tensor, pattern: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return actions_by_pattern(actors, h, pattern), pattern == config.formation

    return partner, {f"teacher{c}": artifact.identity() for c, (_, artifact, _) in loaded.items()}


def training_starts(config: TeacherConfig) -> StatePool | None:
    """Where ``config``'s training episodes begin: None (the task's own initial states) or the
    scripted controller's pool (seeded ``mappo.seed + POOL_SEED``)."""
    if config.starts == "task":
        return None
    seed = config.mappo.seed + POOL_SEED
    return scripted_pool(config.env, POOL_EPISODES, seed, config.start_share, config.mappo.device)


def load(run_dir: str | Path, device: str = "cpu") -> tuple[GaussianActor, Artifact]:
    """(teacher actor on ``device``, its record); never executes code.

    ``record.config`` is the TeacherConfig dict (``TeacherConfig.from_dict`` rebuilds it).
    Raises CheckpointError as :func:`~iamappo.common.artifact.read_artifact`, and if the record
    contradicts itself (its TeacherConfig is invalid, or implies another env or network).
    """
    artifact = read_artifact(run_dir, stage=STAGE, kind="actor")
    actor = artifact.module(GaussianActor, device)
    where = Path(run_dir) / RECORD
    try:
        config = TeacherConfig.from_dict(artifact.config)
    except ConfigError as err:
        raise CheckpointError(f"{where}: its config is not a TeacherConfig ({err})") from err
    expected: dict[str, Any] = {
        "obs_dim": config.env.team_obs_dim,
        "hidden_sizes": list(config.mappo.hidden_sizes),
        "inputs": config.mappo.inputs,
    }
    spec = actor.spec()
    # a record written before a field existed lacks it: compare configs, not dicts
    env = FMAConfig.from_dict(artifact.env or {})
    if {k: spec[k] for k in expected} != expected or env != config.env:
        raise CheckpointError(
            f"{where} contradicts itself: its TeacherConfig implies the network {expected} and "
            f"its own env, the record has the network {spec}; train the stage again"
        )
    return actor, artifact


def load_each(
    dirs: TeacherDirs, device: str = "cpu"
) -> dict[int, tuple[GaussianActor, Artifact, TeacherConfig]]:
    """Each teacher of ``dirs`` by its formation: (actor, record, config), in the given order.

    Raises CheckpointError as :func:`load`, and, with the directories named, for a teacher
    recorded under another formation than its key or two teachers of one formation.
    """
    items = (
        [(int(c), Path(d)) for c, d in dirs.items()]
        if isinstance(dirs, Mapping)
        else [(None, Path(d)) for d in dirs]
    )
    loaded: dict[int, tuple[GaussianActor, Artifact, TeacherConfig]] = {}
    for key, path in items:
        actor, artifact = load(path, device=device)
        config = TeacherConfig.from_dict(artifact.config)
        c = config.formation
        if key is not None and key != c:
            raise CheckpointError(f"{path} is a teacher of F{c}, given as the teacher of F{key}")
        if c in loaded:
            raise CheckpointError(
                f"two teachers of F{c}: {loaded[c][1].path} and {path}; pass one per formation"
            )
        loaded[c] = (actor, artifact, config)
    return loaded


def evaluate(
    run_dir: str | Path, episodes: int = 600, seed: int = 12345, device: str = "cpu"
) -> dict[str, dict[str, float]]:
    """The teacher, the scripted controller and random actions on the same seeded episodes.

    Returns ``{"teacher", "scripted", "random"}``, each a
    :func:`~iamappo.hierarchy.rollout.summarise` of ``episodes`` episodes in the teacher's
    formation.
    """
    actor, artifact = load(run_dir, device)
    config = TeacherConfig.from_dict(artifact.config)
    rule = fixed_rule(config.formation)
    policies = {
        "teacher": actor_policy(actor),
        "scripted": heuristic_policy,
        "random": random_policy,
    }
    return {
        name: evaluate_policy(config.env, policy, rule, episodes, seed, device)
        for name, policy in policies.items()
    }
