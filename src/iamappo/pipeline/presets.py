"""Presets: every stage's configuration for one reproduction, by name (smoke, quick, paper)."""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from typing import Any

from iamappo.common.config import apply_overrides
from iamappo.common.errors import ConfigError
from iamappo.env.config import FMAConfig
from iamappo.mappo.config import MAPPOConfig
from iamappo.stages.distill import DistillConfig
from iamappo.stages.finetune import SELECT_CE, SELECT_IL, FinetuneConfig
from iamappo.stages.imitate import ImitateConfig
from iamappo.stages.teacher import TeacherConfig

ONE_THREAD = 1.2
"""Training on one torch thread is this much slower than on two (env-steps per second at the
paper's batch, 2,170 against 2,600 on the 2-core machine; docs/benchmarks.md)."""

ETA_CPUS = 2
"""The cores of :meth:`Preset.eta_minutes`: the machine the presets' ``seconds`` were timed on."""

SHARED_CORES = 0.94
"""Three one-thread trainings on two cores make this much of the env-steps per second that two
make (the training benchmark, 2026-12-24: 3,447 against 3,669; docs/benchmarks.md)."""

SELECT_EVERY = 20
"""The presets' fine-tuning keeps the best of pi_s, every 20th iterate and the last, scored on
the mean action (FinetuneConfig.select_every; docs/assumptions.md, "Alternative training")."""

SELECT_EPISODES = 256
"""Episodes of each of those scores (FinetuneConfig.select_episodes). Against 64, the same
training kept a better iterate on 3 of 5 seeds and a worse one on 1, for AT and for IA alike
(docs/results.md, "Selection on 256 episodes"). ``quick`` scores on 128, for time."""

EVAL_SEED = 12345
"""Evaluation episodes use seed 12345 + the run's seed: never a training seed."""


@dataclasses.dataclass(frozen=True)
class Preset:
    """Every stage's configuration for one reproduction, each under its stage's run directory
    name. ``seconds`` are rough per-stage wall times on 2 CPU cores, used only for the ETA."""

    name: str
    teacher8: TeacherConfig
    teacher4: TeacherConfig
    distill: DistillConfig
    imitate: ImitateConfig
    finetune_ce: FinetuneConfig
    finetune_il: FinetuneConfig
    episodes: int
    seconds: dict[str, float]
    finetune_ce2: FinetuneConfig | None = None
    """A second AT fine-tuning of the same pi_s (stage ``finetune_ce2``, run beside the
    others), e.g. at another budget: AT's pi_s is then the better of the two by stage
    ``select_ce`` (:func:`~iamappo.stages.finetune.pick` on ``pick_episodes`` episodes), and
    under ``finetune_il.from_at="candidate"`` both are IA's candidates. None: AT is
    ``finetune_ce``'s."""
    pick_episodes: int = 0
    """Episodes on which stages ``select_ce`` and ``select_il`` score every candidate again
    (:class:`~iamappo.stages.finetune.PickConfig`). 0: ``select_il`` compares AT's pi_s with
    IA's on IA's own selection scores (``FinetuneConfig.from_at``); ``finetune_ce2`` needs
    more."""

    def __post_init__(self) -> None:
        if isinstance(self.pick_episodes, bool) or not isinstance(self.pick_episodes, int):
            raise ConfigError(f"pick_episodes={self.pick_episodes!r}: must be an int >= 0")
        if self.pick_episodes < 0:
            raise ConfigError(f"pick_episodes={self.pick_episodes}: must be >= 0 (0: none)")
        runs = {"finetune_ce": self.finetune_ce, "finetune_il": self.finetune_il}
        runs |= {"finetune_ce2": self.finetune_ce2} if self.finetune_ce2 is not None else {}
        rescored = [name for name, config in runs.items() if config.rescore_top]
        if self.pick_episodes and rescored:
            raise ConfigError(
                f"pick_episodes={self.pick_episodes} with {rescored[0]}.rescore_top="
                f"{runs[rescored[0]].rescore_top}: the picks score on the episodes that "
                f"rescore_top selected on, so they would not be fresh (set {rescored[0]}."
                "rescore_top=0, or pick_episodes=0)"
            )
        if self.finetune_ce2 is None:
            if self.pick_episodes and self.finetune_il.from_at != "candidate":
                raise ConfigError(
                    f"pick_episodes={self.pick_episodes}: only stages select_ce and select_il "
                    "pick, and this preset has neither (add a second AT fine-tuning, e.g. "
                    "finetune_ce2.mappo.total_env_steps=2000000, or set "
                    "finetune_il.from_at=candidate, or pick_episodes=0)"
                )
            return
        if self.finetune_ce2.rule != "ce":
            raise ConfigError(
                f"finetune_ce2.rule={self.finetune_ce2.rule!r}: the second AT fine-tuning is "
                "under the central rule (set finetune_ce2.rule=ce)"
            )
        if not self.pick_episodes:
            raise ConfigError(
                "finetune_ce2 needs pick_episodes > 0: stage select_ce picks AT's pi_s from "
                "the two runs on that many episodes (e.g. pick_episodes=1024)"
            )
        if self.finetune_il.from_at == "start":
            raise ConfigError(
                "finetune_il.from_at=start starts IA from AT's pi_s, which with finetune_ce2 "
                "is known only after both AT runs: set finetune_il.from_at=candidate (both AT "
                "runs are IA's candidates) or finetune_il.from_at=no, or finetune_ce2=null"
            )

    @property
    def env(self) -> FMAConfig:
        """The task every stage is trained on (the teachers')."""
        return self.teacher8.env

    @property
    def seed(self) -> int:
        return self.teacher8.mappo.seed

    @property
    def eval_seed(self) -> int:
        return EVAL_SEED + self.seed

    def with_seed(self, seed: int) -> Preset:
        """The preset with every stage seeded from ``seed`` (evaluation: ``EVAL_SEED + seed``)."""
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"seed={seed!r}: must be an int >= 0")
        return self._each(mappo={"seed": seed}, seed=seed)

    def with_device(self, device: str) -> Preset:
        """The preset with every stage on torch device ``device``."""
        return self._each(mappo={"device": device}, device=device)

    def _each(self, mappo: dict, **flat: object) -> Preset:
        second = self.finetune_ce2
        return dataclasses.replace(
            self,
            teacher8=self.teacher8.replace(mappo=mappo),
            teacher4=self.teacher4.replace(mappo=mappo),
            distill=self.distill.replace(**flat),
            imitate=self.imitate.replace(**flat),
            finetune_ce=self.finetune_ce.replace(mappo=mappo),
            finetune_il=self.finetune_il.replace(mappo=mappo),
            finetune_ce2=None if second is None else second.replace(mappo=mappo),
        )

    def override(self, overrides: Mapping[str, Any]) -> Preset:
        """The preset with ``section.key=value`` overrides applied (values already parsed).

        A key that starts with a stage (``teacher8.mappo.total_env_steps``, ``distill.epochs``)
        changes that stage; any other key (``mappo.actor_lr``, ``env.episode_length``,
        ``seed``) changes every stage whose config has it, and must fit at least one. The key
        ``episodes`` sets the evaluation episodes, ``pick_episodes`` those of the picks
        (:attr:`pick_episodes`). ``finetune_ce2.FIELD`` on a preset without a second AT
        fine-tuning makes one, ``finetune_ce``'s config with that change; ``finetune_ce2=null``
        removes it.
        """
        # every change on the fields, the preset built (and checked) once at the end; a second
        # AT run made here is finetune_ce's final config with its own changes, whatever order
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        made: dict[str, Any] | None = None if self.finetune_ce2 is not None else {}
        for key, value in overrides.items():
            head, _, rest = key.partition(".")
            if key in ("episodes", "pick_episodes"):
                fields[key] = value
                continue
            if key == "finetune_ce2" and value is None:
                fields[key] = None
                continue
            if head == "finetune_ce2" and rest and made is not None:
                made[rest] = value
                fields[head] = fields[head] or fields["finetune_ce"]
            stages = _configured(fields["finetune_ce2"] is not None)
            targets = [head] if head in stages and rest else list(stages)
            path = rest if head in stages and rest else key
            hits = 0
            for stage in targets:
                config = fields[stage]
                try:
                    data = apply_overrides(type(config), config.to_dict(), {path: value})
                except ConfigError:
                    if len(targets) == 1:
                        raise
                    continue
                fields[stage] = type(config).from_dict(data)
                hits += 1
            if hits == 0:
                raise ConfigError(
                    f"override {key!r} fits no stage of preset {self.name!r}; write "
                    f"STAGE.FIELD=VALUE with STAGE one of {list(stages)}, or a field some "
                    "stage has (e.g. mappo.actor_lr, env.episode_length, epochs)"
                )
        if made and fields["finetune_ce2"] is not None:
            first = fields["finetune_ce"]
            data = apply_overrides(type(first), first.to_dict(), made)
            fields["finetune_ce2"] = type(first).from_dict(data)
        return Preset(**fields)

    @property
    def graph(self) -> dict[str, tuple[str, ...]]:
        """The stage directories each stage reads under this preset, in the order they run:
        :data:`UPSTREAM`, with what IA's fine-tuning takes from AT's pi_s
        (``finetune_il.from_at``): under ``start``, ``finetune_il`` reads ``finetune_ce``;
        under ``candidate``, the two fine-tunings stay side by side and stage ``select_il``
        (:func:`~iamappo.stages.finetune.select_il`, or :func:`~iamappo.stages.finetune.pick`
        with :attr:`pick_episodes`) after both picks IA's pi_s, which ``evaluate`` reads
        instead of ``finetune_il``'s. With :attr:`finetune_ce2`, stage ``finetune_ce2`` runs
        beside ``finetune_ce`` and ``select_ce`` after both picks AT's pi_s, which
        ``evaluate`` reads instead of ``finetune_ce``'s; ``select_il`` reads both AT runs."""
        graph = dict(UPSTREAM)
        if self.finetune_il.from_at == "start":
            graph["finetune_il"] = (*UPSTREAM["finetune_il"], "finetune_ce")
        second, at_runs = self.finetune_ce2 is not None, self.at_runs
        read = {"finetune_ce": SELECT_CE} if second else {}
        if self.finetune_il.from_at == "candidate":
            read["finetune_il"] = SELECT_IL
        ordered = {}
        for name, upstream in graph.items():
            ordered[name] = upstream
            if name == "evaluate":
                ordered[name] = tuple(read.get(u, u) for u in upstream)
            if name == "finetune_ce" and second:
                ordered["finetune_ce2"] = UPSTREAM["finetune_ce"]
                ordered[SELECT_CE] = (*UPSTREAM["finetune_ce"], *at_runs)
            if name == "finetune_il" and SELECT_IL in read.values():
                ordered[SELECT_IL] = (*UPSTREAM["finetune_il"], *at_runs, "finetune_il")
        return ordered

    @property
    def at_runs(self) -> tuple[str, ...]:
        """The stage directories of AT's fine-tunings: ``finetune_ce``, and ``finetune_ce2``
        with :attr:`finetune_ce2`."""
        second = ("finetune_ce2",) if self.finetune_ce2 is not None else ()
        return ("finetune_ce", *second)

    @property
    def stages(self) -> tuple[str, ...]:
        """This preset's stage directories, in the order they run: :data:`STAGES`, ``select_il``
        after ``finetune_il`` under ``finetune_il.from_at="candidate"``, and ``finetune_ce2``
        and ``select_ce`` after ``finetune_ce`` with :attr:`finetune_ce2`."""
        return tuple(self.graph)

    @property
    def launch_order(self) -> tuple[str, ...]:
        """:attr:`stages` in the order side-by-side runs start those that are ready: the
        longest chain first (a stage's :meth:`stage_seconds` plus the longest chain of the
        stages that read it), ties in :attr:`stages`' order. With a second AT fine-tuning,
        IA's (after imitate) then starts before the AT run that is shorter than it."""
        graph, chain = self.graph, {}
        for name in reversed(graph):
            after = [chain[s] for s in graph if name in graph[s]]
            chain[name] = self.stage_seconds(name) + max(after, default=0.0)
        return tuple(sorted(graph, key=lambda name: -chain[name]))

    def eta_minutes(self, jobs: int = 1) -> float:
        """The preset's rough wall time in minutes on :data:`ETA_CPUS` CPU cores, its stages
        one after the other (``jobs=1``) or side by side as
        :class:`~iamappo.pipeline.reproduce.Pipeline` runs them: up to ``jobs`` at once, each
        started as soon as its upstream stages have finished (in :attr:`launch_order` where
        more are ready than slots are free), each that shares the
        CPUs :data:`ONE_THREAD` times slower on its one core (a stage that runs :func:`alone`
        has them all); more stages than cores share the cores, each at ``cores / stages`` of
        its speed times :data:`SHARED_CORES` (measured for three stages on two cores)."""
        graph = self.graph
        if jobs == 1:
            return math.fsum(self.stage_seconds(name) for name in graph) / 60
        todo, left, done, now = list(self.launch_order), {}, set(), 0.0  # left: at full speed
        while todo or left:
            for name in [s for s in todo if done.issuperset(graph[s])][: jobs - len(left)]:
                own = 1.0 if alone(name, graph) else ONE_THREAD
                left[name] = self.stage_seconds(name) * own
                todo.remove(name)
            crowded = len(left) > ETA_CPUS
            speed = ETA_CPUS / len(left) * SHARED_CORES if crowded else 1.0
            name = min(left, key=left.__getitem__)
            took = left[name] / speed
            now += took
            left = {s: rest - took * speed for s, rest in left.items() if s != name}
            done.add(name)
        return now / 60

    def stage_seconds(self, name: str) -> float:
        """Stage ``name``'s rough wall time on 2 CPU cores (:attr:`seconds`); a
        ``finetune_ce2`` made by an override, ``finetune_ce``'s scaled by the two budgets, and
        its ``select_ce``, ``select_il``'s."""
        if name in self.seconds:
            return self.seconds[name]
        second, first = self.finetune_ce2, self.finetune_ce
        if name == "finetune_ce2" and second is not None:
            ratio = second.mappo.total_env_steps / first.mappo.total_env_steps
            return self.seconds["finetune_ce"] * ratio
        return self.seconds.get(SELECT_IL, 1.0) if name == SELECT_CE else 1.0


def _preset(
    name: str,
    env: FMAConfig,
    teacher8: MAPPOConfig,
    teacher4: MAPPOConfig,
    distill: DistillConfig,
    imitate: ImitateConfig,
    finetune_mappo: dict,
    episodes: int,
    seconds: dict[str, float],
    open_points: bool = False,
    ia_takes_at: str = "no",
    pick_episodes: int = 0,
    edge: bool = False,
    select_episodes: int = SELECT_EPISODES,
    second_at: dict | None = None,
) -> Preset:
    tuned = FinetuneConfig().mappo.replace(**finetune_mappo)
    finetune = {"mappo": tuned, "select_every": SELECT_EVERY, "select_episodes": select_episodes}
    # open_points: both fine-tunings add the shape term to their reward and each agent's own
    # identity to pi_s (docs/assumptions.md, "opening a point in fine-tuning")
    opening = {"reward": "R+R_at+shape", "mappo": tuned.replace(actor_id=True)}
    finetune = finetune | opening if open_points else finetune
    # edge: both fine-tunings also charge the steps near the area's edge (docs/assumptions.md,
    # "an edge closer in fine-tuning")
    finetune = finetune | {"reward": "R+R_at+shape+edge"} if edge else finetune
    at = FinetuneConfig(rule="ce", **finetune)
    return Preset(
        name=name,
        teacher8=TeacherConfig(
            formation=8,
            env=env,
            mappo=teacher8,
            reward="R+split",
            starts="scripted",
            division="central",
        ),
        teacher4=TeacherConfig(formation=4, env=env, mappo=teacher4, starts="scripted"),
        distill=distill,
        imitate=imitate,
        finetune_ce=at,
        # ia_takes_at: what IA's fine-tuning takes from AT's pi_s (docs/assumptions.md, "IA's
        # fine-tuning and AT's pi_s")
        finetune_il=FinetuneConfig(rule="il", from_at=ia_takes_at, **finetune),
        episodes=episodes,
        seconds=seconds,
        # second_at: a second AT fine-tuning, finetune_ce's config with these mappo fields
        # (docs/assumptions.md, "every pick on 1,024 episodes, and a second AT fine-tuning")
        finetune_ce2=None if second_at is None else at.replace(mappo=second_at),
        pick_episodes=pick_episodes,
    )


def _seconds(*values: float, select_il: float) -> dict[str, float]:
    return dict(zip(STAGES, values, strict=True)) | {SELECT_IL: select_il}


STAGES = (
    "teacher4",
    "teacher8",
    "distill",
    "imitate",
    "finetune_ce",
    "finetune_il",
    "evaluate",
    "report",
)
"""The pipeline's stage directories, in the order they run."""

UPSTREAM: dict[str, tuple[str, ...]] = {
    "teacher4": (),
    "teacher8": ("teacher4",),
    "distill": ("teacher8", "teacher4"),
    "imitate": ("distill",),
    "finetune_ce": ("distill",),
    "finetune_il": ("distill", "imitate"),
    "evaluate": ("distill", "imitate", "finetune_ce", "finetune_il"),
    # the report plots the training stages' logs, not only the evaluation: each is upstream, so
    # a fine-tuning that changes behind an unchanged evaluation (IA keeping AT's pi_s) re-runs it
    "report": STAGES[:-1],
}
"""The stage directories each stage reads: what must be finished before it starts (a preset's
own is :attr:`Preset.graph`)."""


def _configured(second_at: bool) -> tuple[str, ...]:
    """The stages of a preset that take a config (an override's ``STAGE.``): with
    ``finetune_ce2`` where it has a second AT fine-tuning."""
    return (*STAGES[:-2], "finetune_ce2") if second_at else STAGES[:-2]


def upstream_of(name: str, graph: Mapping[str, tuple[str, ...]] = UPSTREAM) -> set[str]:
    """Every stage that must finish before stage ``name`` starts: ``graph`` (a
    :attr:`Preset.graph`; :data:`UPSTREAM` by default), closed."""
    found: set[str] = set()
    for up in graph[name]:
        found |= {up} | upstream_of(up, graph)
    return found


def alone(name: str, graph: Mapping[str, tuple[str, ...]] = UPSTREAM) -> bool:
    """Whether stage ``name`` is ordered against every other stage of ``graph`` (each is
    upstream or downstream of it), so that side by side nothing can ever run beside it: under
    :data:`UPSTREAM`, the teachers, distill, evaluate and report. Such a stage takes every CPU;
    the others share them."""
    before = upstream_of(name, graph)
    return all(s in before or name in upstream_of(s, graph) for s in graph if s != name)


def usable_cpus() -> int:
    """The CPUs this process may run on: its affinity where the OS keeps one (Linux), else
    every CPU. A pipeline's stages and a local sweep's Ray instance are sized by it, so that a
    run under ``taskset`` or a container's CPU set does not put more threads on its cores."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def stage_threads(
    name: str, cpus: int, jobs: int, graph: Mapping[str, tuple[str, ...]] = UPSTREAM
) -> int:
    """Torch threads of stage ``name`` when up to ``jobs`` stages of ``graph`` run side by side
    on ``cpus`` CPUs: all of them if it runs :func:`alone`, else ``cpus // jobs`` (at least
    one). It depends on the stage, not on timing, so a run's stages use the same threads every
    time."""
    return cpus if alone(name, graph) else max(1, cpus // jobs)


_SMOKE_TEACHER = MAPPOConfig(
    total_env_steps=2_000, num_envs=16, rollout_steps=10, update_epochs=2, hidden_sizes=(16, 16)
)

_TASK = FMAConfig(teammate_order="nested")
"""The presets' task: task ``v2`` with pi_s's teammate slots listing each agent's F4 team first
(docs/assumptions.md, "teammate slots of h'_i")."""

PRESETS: dict[str, Preset] = {
    "paper": _preset(
        "paper",
        env=_TASK,
        teacher8=MAPPOConfig(total_env_steps=1_000_000, inputs="relative"),
        teacher4=MAPPOConfig(total_env_steps=1_000_000),
        # collect="central": the student distilled on the hierarchy's own states
        # (docs/assumptions.md, "replay memory B")
        distill=DistillConfig(
            inputs="relative", dagger_rounds=2, dagger_episodes=64, collect="central"
        ),
        imitate=ImitateConfig(dagger_rounds=4, dagger_episodes=128),
        finetune_mappo={"total_env_steps": 1_500_000},
        episodes=600,
        seconds=_seconds(280, 290, 270, 80, 410, 440, 22, 9, select_il=20),
        open_points=True,
        ia_takes_at="candidate",
        # pick_episodes: IA's pi_s, its own or AT's, picked on 1,024 more episodes
        # (docs/assumptions.md, "every pick on 1,024 episodes")
        pick_episodes=1024,
        edge=True,
        second_at={"actor_lr": 1e-3, "total_env_steps": 1_000_000},
    ),
    "quick": _preset(
        "quick",
        env=_TASK,
        # the teachers' updates in 5 passes over each rollout, not 10: about 0.7 of the time;
        # the F4 teacher at 300k env-steps, where its training return levels off
        # (docs/assumptions.md, "presets")
        teacher8=MAPPOConfig(total_env_steps=450_000, inputs="relative", update_epochs=5),
        teacher4=MAPPOConfig(total_env_steps=300_000, update_epochs=5),
        distill=DistillConfig(
            episodes_per_teacher=96,
            capacity=115_200,
            epochs=25,
            dagger_rounds=1,
            dagger_episodes=16,
            inputs="relative",
        ),
        imitate=ImitateConfig(episodes=128, epochs=20, dagger_rounds=2, dagger_episodes=32),
        # a std of 0.3, not fine-tuning's 0.1: at 200k env-steps it repaired a student that
        # leaves the area, which 0.1 did not (docs/assumptions.md, "exploration, judged by the
        # mean action"); each iterate scored on 128 episodes, not 256
        finetune_mappo={"total_env_steps": 130_000, "init_log_std": math.log(0.3)},
        select_episodes=128,
        episodes=200,
        # seconds: a clean-clone run's stage times on a 2-core VM (2026-12-25, 521 s of stages;
        # docs/benchmarks.md), those that ran on one thread beside another divided by ONE_THREAD
        seconds=_seconds(100, 175, 71, 42, 78, 78, 19, 12, select_il=5),
    ),
    "smoke": _preset(
        "smoke",
        env=_TASK.replace(episode_length=20),
        teacher8=_SMOKE_TEACHER,
        teacher4=_SMOKE_TEACHER,
        distill=DistillConfig(
            episodes_per_teacher=4,
            holdout_episodes=2,
            num_envs=4,
            capacity=640,
            epochs=2,
            dagger_rounds=1,
            dagger_episodes=2,
            batch_size=256,
        ),
        imitate=ImitateConfig(
            episodes=8, heldout_episodes=4, epochs=2, batch_size=256, hidden_sizes=(16,)
        ),
        finetune_mappo={
            "total_env_steps": 800,
            "num_envs": 8,
            "rollout_steps": 10,
            "update_epochs": 2,
        },
        episodes=16,
        seconds=_seconds(2, 2, 2, 1, 2, 2, 2, 8, select_il=1),
    ),
}
"""``smoke`` checks the pipeline in seconds (numbers mean nothing); ``quick`` finishes in minutes
and shows what its budget allows; ``paper`` is the budget our reported results use."""


def preset(name: str) -> Preset:
    """The preset called ``name``; ConfigError listing the valid names otherwise."""
    if name not in PRESETS:
        raise ConfigError(f"preset={name!r}: expected one of {sorted(PRESETS)}")
    return PRESETS[name]
