"""Stage ``finetune``: alternative training (AT), paper section III-D.

The distilled student pi_s is fine-tuned by MAPPO (the trainer of the teachers, not a second
PPO) while a frozen division rule picks every agent's pattern: the central rule pi_f* (rule
``ce``, giving AT-MAPPO) or the imitated pi_f (rule ``il``, giving IA-MAPPO). The reward adds
R_at (eq. vf), which pulls the groups' centres together, to the paper's R(t): R + w_at * R_at,
or R_at alone.

``train`` writes, into its directory (``finetune_ce``, ``finetune_il`` in a reproduce run)::

    artifact.json         the record (stage "finetune", kind "actor"; config = FinetuneConfig,
                          upstream = "distill" and, under rule il, "imitate")
    weights.safetensors   the fine-tuned pi_s's state dict
    checkpoints/          the resumable run's checkpoints
    metrics.csv           one row per MAPPO iteration; ``episode/R_at`` is the paper's Fig. 4b
    tensorboard/          the same

``select_il`` writes IA's pi_s of ``from_at="candidate"`` from two finished fine-tunings (the
pipeline runs them side by side and this after both): an artifact as ``train``'s, without the
run's files. ``pick`` writes the best of several finished fine-tunings of one pi_s, each scored
again on episodes of its own (:class:`PickConfig`; the pipeline's ``select_ce`` between AT's
runs, and ``select_il`` between IA's and AT's where the preset has ``pick_episodes``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from iamappo.common.artifact import (
    WEIGHTS,
    Artifact,
    check_upstream,
    read_artifact,
    state_bytes,
    write_artifact,
)
from iamappo.common.checkpoint import config_differences
from iamappo.common.config import ConfigBase
from iamappo.common.errors import CheckpointError, ConfigError
from iamappo.common.networks import GaussianActor, with_own_identity
from iamappo.env.config import FMAConfig
from iamappo.hierarchy.rollout import RESCORE_SEED, SELECT_SEED, selection_score
from iamappo.hierarchy.rules import CentralRule, DivisionRule, LearnedRule
from iamappo.mappo.config import MAPPOConfig
from iamappo.mappo.trainer import (
    RewardFn,
    Task,
    attracted_reward,
    edged_reward,
    shaped_reward,
    slotted_reward,
    term_reward,
)
from iamappo.mappo.trainer import train as train_mappo
from iamappo.stages import distill, imitate

STAGE = "finetune"
RULES = ("ce", "il")
FROM_AT = ("no", "start", "candidate")
AT_REWARDS = ("R+R_at", "R_at", "R+R_at+shape", "R+R_at+shape+edge")
SELECT_IL = "select_il"
"""The reproduce run's directory of :func:`select_il`'s artifact, IA's pi_s under
``from_at="candidate"`` (a stage of its own, after both fine-tunings)."""
SELECT_CE = "select_ce"
"""The reproduce run's directory of AT's pi_s picked by :func:`pick` from AT's fine-tunings
(``finetune_ce`` and ``finetune_ce2``), where the preset has a second one."""
PICKS = {"finetune_ce": SELECT_CE, "finetune_il": SELECT_IL}
"""The stage that stands for each fine-tuning's pi_s where a run has it: AT's, IA's."""


def _default_mappo() -> MAPPOConfig:
    # pi_s's input statistics stay as distilled, and the std is held at 0.1 (its log to the six
    # decimals it was measured with): see docs/assumptions.md, "Alternative training"
    return MAPPOConfig(
        total_env_steps=500_000,
        update_obs_norm=False,
        learn_std=False,
        init_log_std=-2.302585,
    )


@dataclasses.dataclass(frozen=True)
class FinetuneConfig(ConfigBase):
    """An AT run: which frozen division rule, which reward, and the trainer's hyperparameters.

    ``mappo.hidden_sizes`` and ``mappo.inputs`` are not used: actor and critic take the
    student's (the actor is the student's network); the record keeps the config as given. A
    partial ``mappo`` mapping in :meth:`from_dict` overrides these fine-tuning defaults, not
    MAPPOConfig's.
    """

    rule: str = "ce"
    """The frozen division rule: ``ce``, the central rule pi_f* (AT-MAPPO); ``il``, the
    imitated pi_f (IA-MAPPO)."""
    reward: str = "R+R_at"
    """``R+R_at``: R(t) + w_at R_at (our default); ``R_at``: the paper's literal AT reward;
    ``R+R_at+shape``: R(t) + w_at R_at plus each agent's share of its group's formation error
    without the tolerance phi_f (:attr:`RewardTerms.shape`), which a group gathered into one
    point pays where R_f does not (a learner's shaping; evaluation and selection use R);
    ``R+R_at+shape+edge``: that, plus each agent's R_a as if the area's edge were
    ``edge_margin`` closer (:func:`~iamappo.mappo.trainer.edged_reward`), which charges the steps
    that lead out of the area where R_a charges only the rare steps out (a learner's shaping
    too)."""
    w_at: float = 1.0
    """Weight of R_at in every reward but ``R_at``."""
    edge_margin: float = 1.0
    """How much closer (m) the edge of ``R+R_at+shape+edge`` lies; unused by the others."""
    shape_weight: float = 1.0
    """Weight of the shape term in the rewards with ``shape``; unused by the others."""
    slot_weight: float = 0.0
    """Weight of each agent's distance from its own vertex (:attr:`RewardTerms.slot`, a
    learner's shaping like the shape term), added to any reward; 0: none."""
    mappo: MAPPOConfig = dataclasses.field(default_factory=_default_mappo)
    """The trainer's hyperparameters (defaults: fine-tuning's, see docs/assumptions.md)."""
    select_every: int = 0
    """Before the first iteration, every this many, and after the last, score the actor on
    ``select_episodes`` episodes of its own task (the frozen rule, R(t), mean actions; seeds
    :data:`SELECT_SEED` + ``mappo.seed``, never an evaluation's) and keep the best-scoring one
    (pi_s itself, if no iterate beats it) as the artifact; its record's ``info.selected`` says
    which. 0: the last iterate, as trained."""
    select_episodes: int = 64
    """Episodes of each score of ``select_every``."""
    select_restart: bool = False
    """With ``select_every``: after a score below the best so far, training goes on from the
    best-scored actor (its weights and input statistics; the critic and the optimisers' state
    go on as they are)
    instead of the iterate just scored. False: the scores only pick the artifact."""
    rescore_top: int = 0
    """With ``select_every``: after the training, the this-many best-scored actors are scored
    again on ``rescore_episodes`` other episodes (seeds :data:`RESCORE_SEED` + ``mappo.seed``)
    and the best of them by this score is kept; with ``from_at="candidate"`` AT's pi_s is
    compared with it on those episodes too. ``info.selected`` records every candidate's two
    scores. A score on few episodes ranks policies whose episodes differ by a collision
    poorly (docs/assumptions.md). 0: the best by ``select_every``'s score alone."""
    rescore_episodes: int = 1024
    """Episodes of ``rescore_top``'s score."""
    from_at: str = "no"
    """What IA's fine-tuning takes from AT-MAPPO's pi_s (the ``finetune_ce`` artifact, pi_s
    fine-tuned under the central rule), under rule ``il`` only: ``no``, nothing (the paper);
    ``start``, the training starts from it instead of the distilled pi_s; ``candidate``, the
    training starts from the distilled pi_s and AT's pi_s is one more candidate of
    ``select_every``'s selection, scored on the same episodes and kept if it scores better
    than every iterate (then the artifact is AT's actor, its own network: with or without the
    identity, whatever ``mappo.actor_id`` says). In a pipeline, ``start`` makes the stage wait
    for ``finetune_ce``; ``candidate`` lets them run side by side and the stage ``select_il``
    after both makes the pick (:func:`select_il`; a learner's choice, docs/hierarchy.md)."""

    def validate(self) -> None:
        self.need(self.rule in RULES, "rule", f"must be one of {list(RULES)}")
        self.need(self.reward in AT_REWARDS, "reward", f"must be one of {list(AT_REWARDS)}")
        self.need(self.w_at >= 0, "w_at", "must be >= 0")
        self.need(self.edge_margin > 0, "edge_margin", "must be > 0 (m)")
        self.need(self.shape_weight > 0, "shape_weight", "must be > 0")
        self.need(self.slot_weight >= 0, "slot_weight", "must be >= 0 (0: no slot term)")
        self.need(self.select_every >= 0, "select_every", "must be >= 0 (0: no selection)")
        self.need(self.select_episodes >= 1, "select_episodes", "must be >= 1")
        self.need(
            self.select_every > 0 or not self.select_restart,
            "select_restart",
            "needs the scores of select_every > 0 (set select_every, or select_restart=false)",
        )
        self.need(self.rescore_top >= 0, "rescore_top", "must be >= 0 (0: no second score)")
        self.need(self.rescore_episodes >= 1, "rescore_episodes", "must be >= 1")
        self.need(
            self.select_every > 0 or not self.rescore_top,
            "rescore_top",
            "scores again the best of select_every's scores: set select_every > 0, or "
            "rescore_top=0",
        )
        self.need(self.from_at in FROM_AT, "from_at", f"must be one of {list(FROM_AT)}")
        self.need(
            self.from_at == "no" or self.rule == "il",
            "from_at",
            "AT's pi_s is what rule 'ce' makes: only rule 'il' can take it (set from_at='no')",
        )
        self.need(
            self.from_at != "candidate" or self.select_every > 0,
            "from_at",
            "'candidate' needs the scores of select_every > 0 (set select_every)",
        )


def at_reward(
    reward: str,
    w_at: float = 1.0,
    env_config: FMAConfig | None = None,
    edge_margin: float = 1.0,
    shape_weight: float = 1.0,
    slot_weight: float = 0.0,
) -> RewardFn:
    """Each agent's share ``[B, N]`` of the AT reward ``reward`` (one of :data:`AT_REWARDS`):
    R + w_at R_at, R_at alone, R + w_at R_at + ``shape_weight`` x the shape term, or that + the
    edge term of ``env_config``'s area ``edge_margin`` closer (``+edge`` needs
    ``env_config``); each plus ``slot_weight`` x the slot term where ``slot_weight`` > 0."""
    base = _at_reward(reward, w_at, env_config, edge_margin, shape_weight)
    return slotted_reward(base, slot_weight) if slot_weight > 0 else base


def _at_reward(
    reward: str,
    w_at: float,
    env_config: FMAConfig | None,
    edge_margin: float,
    shape_weight: float,
) -> RewardFn:
    if reward == "R_at":
        return term_reward("R_at")
    attracted = attracted_reward(w_at)
    if reward == "R+R_at+shape+edge":
        if env_config is None:
            raise ValueError(f"reward={reward!r} needs env_config: the area's edge is its")
        return edged_reward(shaped_reward(attracted, shape_weight), env_config, edge_margin)
    return shaped_reward(attracted, shape_weight) if reward == "R+R_at+shape" else attracted


def frozen_rule(
    rule: str, distill_dir: str | Path, imitate_dir: str | Path | None, device: str = "cpu"
) -> tuple[DivisionRule, dict[str, dict[str, Any]]]:
    """(the frozen rule, the identities it adds to the upstream): the central rule and nothing,
    or pi_f of ``imitate_dir`` (refused unless imitated under the pi_s of ``distill_dir``)
    and ``{"imitate": its identity}``."""
    if rule == "ce":
        return CentralRule(), {}
    if imitate_dir is None:
        raise ConfigError("rule='il' needs the imitate stage's directory (imitate_dir)")
    pi_f, artifact = imitate.load(imitate_dir, distill_dir, device=device)
    for p in pi_f.parameters():
        p.requires_grad_(False)
    pi_f.eval()
    return LearnedRule(pi_f), {"imitate": artifact.identity()}


def train(
    config: FinetuneConfig,
    distill_dir: str | Path,
    out_dir: str | Path,
    imitate_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    at_dir: str | Path | None = None,
) -> Path:
    """Fine-tune pi_s of ``distill_dir`` under the frozen rule; write its artifact
    (``artifact.json`` + ``weights.safetensors``).

    ``imitate_dir`` (pi_f) is needed under rule ``il``; ``at_dir`` (an AT run fine-tuned from
    the same pi_s under rule ``ce``) with ``from_at`` ``start`` or ``candidate``, and only
    then. ``out_dir`` also holds ``checkpoints/``, ``metrics.csv`` (``episode/R_at`` is the
    paper's Fig. 4b) and ``tensorboard/``. The critic starts from scratch; the actor from pi_s
    (or, with ``from_at="start"``, the AT run's). With ``from_at="candidate"`` the record's
    ``info.at`` holds the AT actor's score and whether it was kept. A directory that holds a
    run is refused unless ``resume`` (TrainingError). Returns ``out_dir``.
    """
    out = Path(out_dir)
    student, student_artifact = distill.load(distill_dir)
    env_config = FMAConfig.from_dict(student_artifact.env or {})
    rule, extra = frozen_rule(config.rule, distill_dir, imitate_dir, config.mappo.device)
    # the actor is pi_s's network; the record keeps the config as given (what a cache compares)
    spec = student.spec()
    mappo = config.mappo.replace(hidden_sizes=tuple(spec["hidden_sizes"]), inputs=spec["inputs"])
    upstream = {"distill": student_artifact.identity(), **extra}
    if (at_dir is not None) != (config.from_at != "no"):
        raise ConfigError(
            f"from_at={config.from_at!r} with at_dir={at_dir}: 'start' and 'candidate' need "
            "the AT run's directory (at_dir), and only they take one"
        )
    at_actor = None
    if at_dir is not None:
        at_actor, at_artifact = load(at_dir, distill_dir, rule="ce", device=config.mappo.device)
        upstream["finetune_ce"] = at_artifact.identity()
    if config.from_at == "start":
        student = at_actor
        if student.own_id and not mappo.actor_id:
            raise ConfigError(
                f"mappo.actor_id=false, but the AT run {at_dir} it starts from has each "
                "agent's identity: set mappo.actor_id=true (or from_at='no')"
            )
    # mappo.actor_id: pi_s widened by each agent's one-hot (new weights at zero), unless the
    # actor it starts from has one already
    widen = mappo.actor_id and not student.own_id
    start = with_own_identity(student, env_config.num_agents) if widen else student
    meta = {
        "stage": STAGE,
        "config": config,
        "env": env_config,
        "upstream": upstream,
    }
    select, rescore = _scores(config, env_config, distill_dir, imitate_dir)
    learner = train_mappo(
        env_config,
        mappo,
        Task(
            division=rule,
            reward=at_reward(
                config.reward,
                config.w_at,
                env_config,
                config.edge_margin,
                config.shape_weight,
                config.slot_weight,
            ),
        ),
        out,
        run_meta=meta,
        resume=resume,
        progress=progress,
        init_actor=start.state_dict(),
        select=select,
        select_every=config.select_every,
        select_restart=config.select_restart,
        rescore=rescore,
        rescore_top=config.rescore_top,
    )
    kept = learner.actor
    info = None if learner.selected is None else {"selected": learner.selected}
    if config.from_at == "candidate":  # validate and the at_dir check guarantee these
        assert at_actor is not None and select is not None and info is not None
        kept, info = _at_or_own(kept, info, at_actor, select, rescore)
    _write(out, config, kept, upstream, env_config, info)
    return out


def _scores(
    config: FinetuneConfig,
    env_config: FMAConfig,
    distill_dir: str | Path,
    imitate_dir: str | Path | None,
) -> tuple[Callable[[GaussianActor], float] | None, Callable[[GaussianActor], float] | None]:
    """(``select_every``'s score, ``rescore_top``'s), each None where the config has none,
    under one frozen rule of their own (a training's is left as it is): the selection's on
    ``select_episodes`` episodes of seed :data:`SELECT_SEED` + ``mappo.seed``, the second on
    ``rescore_episodes`` of :data:`RESCORE_SEED` + ``mappo.seed``."""
    if not (config.select_every or config.rescore_top):
        return None, None
    device, seed = config.mappo.device, config.mappo.seed
    rule = frozen_rule(config.rule, distill_dir, imitate_dir, device)[0]
    select = rescore = None
    if config.select_every:
        select = selection_score(
            env_config, rule, config.select_episodes, SELECT_SEED + seed, device
        )
    if config.rescore_top:
        rescore = selection_score(
            env_config, rule, config.rescore_episodes, RESCORE_SEED + seed, device
        )
    return select, rescore


def _write(
    out: str | Path,
    config: FinetuneConfig | PickConfig,
    kept: GaussianActor,
    upstream: dict[str, dict[str, Any]],
    env_config: FMAConfig,
    info: dict[str, Any] | None,
) -> None:
    """The stage's artifact: ``kept``'s weights and its record."""
    write_artifact(
        out,
        stage=STAGE,
        kind="actor",
        files={WEIGHTS: state_bytes(kept)},
        config=config.to_dict(),
        upstream=upstream,
        env=env_config.to_dict(),
        network=kept.spec(),
        info=info,
    )


def _at_or_own(
    own: GaussianActor,
    info: dict[str, Any],
    at_actor: GaussianActor,
    select: Callable[[GaussianActor], float],
    rescore: Callable[[GaussianActor], float] | None = None,
) -> tuple[GaussianActor, dict[str, Any]]:
    """(the kept actor, its record's info) of ``from_at="candidate"``: AT's actor scored by
    ``select``, kept if strictly better than IA's pick ``own`` of ``info["selected"]`` (a tie
    keeps IA's own); with ``rescore`` (``rescore_top``), by the rescored scores instead."""
    at = {"score": float(select(at_actor))}
    if rescore is None:
        better = at["score"] > info["selected"]["score"]
    else:
        at["rescored"] = float(rescore(at_actor))
        better = at["rescored"] > info["selected"]["rescored"]
    return (at_actor if better else own), info | {"at": at | {"kept": better}}


def select_il(
    config: FinetuneConfig,
    distill_dir: str | Path,
    imitate_dir: str | Path,
    own_dir: str | Path,
    at_dir: str | Path,
    out_dir: str | Path,
) -> Path:
    """IA's pi_s under ``from_at="candidate"`` from two finished fine-tunings, so that they
    can run side by side (the pipeline's stage ``select_il``): ``own_dir``, IA's, trained as
    ``config`` with ``from_at="no"``, and ``at_dir``, AT's from the same pi_s.

    AT's pi_s is scored under pi_f on the selection episodes of IA's training and kept if it
    scores better than IA's pick: the artifact written into ``out_dir`` is the one
    ``train(config, ..., at_dir=at_dir)`` writes (the same weights, config and ``info``),
    its upstream naming IA's run (``finetune_il``) besides. Refuses an ``own_dir`` trained
    under another config (CheckpointError). Returns ``out_dir``.
    """
    if config.from_at != "candidate":
        raise ConfigError(
            f"from_at={config.from_at!r}: only 'candidate' selects between IA's fine-tuned "
            "pi_s and AT's (set from_at='candidate')"
        )
    device = config.mappo.device
    own, own_artifact = load(own_dir, distill_dir, imitate_dir, rule="il", device=device)
    trained = config.replace(from_at="no")
    found = FinetuneConfig.from_dict(own_artifact.config)
    if found != trained:
        differ = "; ".join(
            f"{key}: {was} there, {want} here"
            for key, was, want in config_differences(found.to_dict(), trained.to_dict())
        )
        raise CheckpointError(
            f"{own_dir} was fine-tuned under another config than this one with "
            f"from_at='no' ({differ}): pass the IA run fine-tuned so, or fine-tune it again"
        )
    at_actor, at_artifact = load(at_dir, distill_dir, rule="ce", device=device)
    env_config = FMAConfig.from_dict(own_artifact.env or {})
    select, rescore = _scores(config, env_config, distill_dir, imitate_dir)
    assert select is not None  # from_at="candidate" validates select_every > 0
    kept, info = _at_or_own(own, own_artifact.info, at_actor, select, rescore)
    upstream = own_artifact.upstream | {
        "finetune_ce": at_artifact.identity(),
        "finetune_il": own_artifact.identity(),
    }
    _write(out_dir, config, kept, upstream, env_config, info)
    return Path(out_dir)


@dataclasses.dataclass(frozen=True)
class PickConfig(ConfigBase):
    """:func:`pick`: the best of several finished fine-tunings of one pi_s, each scored again
    under one frozen rule on episodes that their selections did not play (those of
    ``FinetuneConfig.rescore_top``: a pipeline refuses both at once)."""

    rule: str = "ce"
    """The frozen rule of the score: ``ce``, the central rule (AT's pick); ``il``, the imitated
    pi_f (IA's)."""
    episodes: int = 1024
    """Episodes of each candidate's score (seeds :data:`RESCORE_SEED` + ``seed``, those of
    ``FinetuneConfig.rescore_top``): the mean R(t) per episode of its mean actions."""
    seed: int = 0
    """The run's seed (the fine-tunings' ``mappo.seed``)."""
    device: str = "cpu"
    """The torch device of the scoring episodes."""

    def validate(self) -> None:
        self.need(self.rule in RULES, "rule", f"must be one of {list(RULES)}")
        self.need(self.episodes >= 1, "episodes", "must be >= 1")
        self.need(self.seed >= 0, "seed", "must be >= 0")


def pick(
    config: PickConfig,
    distill_dir: str | Path,
    candidates: Mapping[str, str | Path],
    out_dir: str | Path,
    imitate_dir: str | Path | None = None,
) -> Path:
    """The best of ``candidates`` (name -> a finished fine-tuning of the pi_s of
    ``distill_dir``, under either rule), each scored under ``config.rule`` on
    ``config.episodes`` episodes of seed :data:`RESCORE_SEED` + ``config.seed``: its actor is
    written into ``out_dir`` as a ``finetune`` artifact of rule ``config.rule`` (the rule it
    acts under), its upstream naming each candidate, ``info`` every candidate's score and which
    was kept (``picked``; a tie keeps the first named). ``imitate_dir`` (pi_f) is needed under
    rule ``il`` and checked against every candidate fine-tuned under it. Returns ``out_dir``.
    """
    if not candidates:
        raise ConfigError("pick needs at least one candidate fine-tuning (candidates is empty)")
    rule, upstream = frozen_rule(config.rule, distill_dir, imitate_dir, config.device)
    student = read_artifact(distill_dir, stage="distill")
    upstream = {"distill": student.identity(), **upstream}
    env_config = FMAConfig.from_dict(student.env or {})
    score = selection_score(
        env_config, rule, config.episodes, RESCORE_SEED + config.seed, config.device
    )
    scores: dict[str, float] = {}
    best: tuple[str, GaussianActor] | None = None
    for name, run_dir in candidates.items():
        trained_under = read_artifact(run_dir, stage=STAGE).config.get("rule")
        under = imitate_dir if trained_under == "il" else None
        actor, artifact = load(run_dir, distill_dir, under, device=config.device)
        upstream[name] = artifact.identity()
        scores[name] = float(score(actor))
        if best is None or scores[name] > scores[best[0]]:
            best = (name, actor)
    assert best is not None
    _write(out_dir, config, best[1], upstream, env_config, {"picked": best[0], "scores": scores})
    return Path(out_dir)


def load(
    run_dir: str | Path,
    distill_dir: str | Path | None = None,
    imitate_dir: str | Path | None = None,
    rule: str | None = None,
    device: str = "cpu",
) -> tuple[GaussianActor, Artifact]:
    """(fine-tuned pi_s on ``device``, its record); never executes code.

    ``record.config`` is the FinetuneConfig dict (a :func:`pick`'s: its PickConfig). Refuses it
    (CheckpointError) if it was fine-tuned under another rule than ``rule`` (``"ce"``/``"il"``),
    from another pi_s than the one in ``distill_dir``, or under another pi_f than the one in
    ``imitate_dir``.
    """
    artifact = read_artifact(run_dir, stage=STAGE, kind="actor")
    actor = artifact.module(GaussianActor, device)
    recorded = artifact.config.get("rule")
    if rule is not None and recorded != rule:
        raise CheckpointError(
            f"{run_dir} was fine-tuned under rule {recorded!r}, not {rule!r}: pass the run "
            f"fine-tuned under {rule!r}"
        )
    links = (
        ("distill", distill_dir, f"distill run (the pi_s {run_dir} was fine-tuned from)"),
        ("imitate", imitate_dir, f"imitate run (the pi_f {run_dir} was fine-tuned under)"),
    )
    for name, given, what in links:
        if given is not None:
            actual = read_artifact(given, stage=name).identity()
            check_upstream(artifact.upstream.get(name, {}), actual, what=what)
    return actor, artifact
