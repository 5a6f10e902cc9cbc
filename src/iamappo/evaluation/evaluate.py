"""Evaluation: the six methods on the same seeded episodes, summarised and written to disk.

Every method runs the same E episodes (common random numbers): one batch of B = E envs built with
``FMAEnv(config, num_envs=E, seed=seed)`` and reset by ``rollout(..., seed=seed)``, so every
method starts from the same E initial states. The env configuration is the student's (the
``env`` of the distill stage's record). Per method the per-episode returns, event counts and
bits are kept (:class:`MethodResult`), and :meth:`MethodResult.metrics` reduces them to the
fields of :data:`METRIC_FIELDS`. :func:`write` stores ``metrics.json`` (schema ``iamappo-metrics``,
version 4, checked by :func:`validate_metrics`; version 3, without the group figures, is still
read), ``metrics.csv`` and ``metrics.md``, and the
stage's ``artifact.json`` binding the evaluation's config (episodes, seed, methods) and the
identities of the artifacts it ran to the sha256 of those files; the schema is documented in
``docs/evaluation.md``.
"""

from __future__ import annotations

import concurrent.futures
import csv
import ctypes
import dataclasses
import functools
import io
import json
import math
import multiprocessing
import multiprocessing.context
import os
import signal
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from iamappo.common.artifact import read_artifact, write_artifact
from iamappo.common.config import is_int, is_number
from iamappo.common.errors import CheckpointError, ConfigError
from iamappo.common.lock import hold
from iamappo.common.stats import mean_ci95
from iamappo.env.config import FMAConfig
from iamappo.env.core import EVENTS, TERMS
from iamappo.env.fma import FMAEnv
from iamappo.evaluation.methods import METHODS, Artifacts, Method, build, method
from iamappo.hierarchy import comm
from iamappo.hierarchy.rollout import ACTIONS, Episode, Policy, rollout
from iamappo.hierarchy.rules import DivisionRule
from iamappo.stages import distill

STAGE = "evaluate"
SCHEMA = "iamappo-metrics"
SCHEMA_VERSION = 4
READ_VERSIONS = (3, 4)
"""The versions :func:`validate_metrics` reads: version 3 lacks :data:`GROUP_FIELDS`."""
ARTIFACT_FIELDS = ("distill", "imitate", "finetune_ce", "finetune_il")
FILES = ("metrics.json", "metrics.csv", "metrics.md")

TEXT_FIELDS = ("paper_row", "rule", "policy")
"""Per-method text fields: the paper's Table III row, the division rule and the pi_s used."""

METRIC_FIELDS: dict[str, str] = {
    "R_per_step": "mean R(t) per step",
    "R_per_step_ci95": "95 % CI half-width of R_per_step",
    "R_per_episode": "mean per-episode return sum_t R(t)",
    "R_per_episode_ci95": "95 % CI half-width of R_per_episode",
    "R_f": "mean per-episode sum of R_f",
    "R_a": "mean per-episode sum of R_a",
    "R_e": "mean per-episode sum of R_e",
    "R_at": "mean per-episode sum of R_at",
    "collisions": "adversary collisions (agent-steps) per episode",
    "disconnections": "teammate pairs beyond delta_com, summed over steps, per episode",
    "out_of_area": "agent-steps outside the target area per episode",
    "switches": "formation switches per episode",
    "formation_ok": "share of steps on which every group is within phi_f of its template (R_f = 0)",
    "formation_ok_collapsed": "share of steps with R_f = 0 on which some held group is collapsed "
    "(a point within phi_f of its template)",
    "group_spread": "mean spread of the held groups (members' mean distance from their centre "
    "over the template's circumradius: 1 on the template, 0 for a point)",
    "collapsed_share": "share of held group-steps with spread < 0.5",
    "split_share": "share of steps on which some agent holds a pattern other than the largest",
    "mixed_share": "share of steps on which the agents do not all hold the same pattern",
    "R_at_per_split_step": "mean R_at on the split steps (R_at = 0 when united); R_at per "
    "episode = steps * split_share * R_at_per_split_step",
    "comm_up_kB": "up-link kB per episode (1 kB = 1000 B)",
    "comm_down_kB": "down-link kB per episode",
    "comm_overall_kB": "up + down kB per episode",
    "wall_time_s": "wall time of the method's rollout (s)",
}
"""Per-method numeric fields of ``metrics.json`` and ``metrics.csv``, with their meaning."""

_NON_NEGATIVE = (
    "collisions",
    "disconnections",
    "out_of_area",
    "switches",
    "wall_time_s",
    "group_spread",
)
_SHARES = ("formation_ok", "split_share", "mixed_share", "formation_ok_collapsed")
GROUP_FIELDS = ("formation_ok_collapsed", "group_spread", "collapsed_share")
"""The fields version 4 of ``metrics.json`` added: what R_f does not see, whether the held groups
are shapes or points (docs/evaluation.md)."""


@dataclasses.dataclass(frozen=True)
class MethodResult:
    """One method on the E evaluation episodes."""

    method: Method
    returns: torch.Tensor  # [E, 5] float64 per-episode sums, named by Episode.REWARD_NAMES
    events: torch.Tensor  # [E, 4] float64 per-episode counts, named by EVENTS
    communication: comm.Bits  # up, down: [E] float64 per-episode bits of the division rule
    steps: int  # T, steps per episode
    wall_time_s: float  # env construction and rollout
    shares: torch.Tensor  # [E, 4] float64 per-episode shares of steps, named by _SHARES
    groups: torch.Tensor  # [E, 3] float64 per-episode sums, named by Episode.GROUP_NAMES

    def metrics(self) -> dict[str, float | str]:
        """The fields of :data:`TEXT_FIELDS` and :data:`METRIC_FIELDS` for this method."""
        r = self.returns[:, Episode.REWARD_NAMES.index("R")]
        r_step, r_step_ci = mean_ci95(r / self.steps)
        r_episode, r_episode_ci = mean_ci95(r)
        kb = self.communication.kilobytes()
        out: dict[str, float | str] = {
            "paper_row": self.method.paper_row,
            "rule": self.method.rule,
            "policy": self.method.policy,
            "R_per_step": r_step,
            "R_per_step_ci95": r_step_ci,
            "R_per_episode": r_episode,
            "R_per_episode_ci95": r_episode_ci,
        }
        means = dict(zip(Episode.REWARD_NAMES, self.returns.mean(0).tolist(), strict=True))
        out |= {name: means[name] for name in TERMS}
        events = self.events.mean(0)
        out |= {name: float(events[k]) for k, name in enumerate(EVENTS)}
        shares = self.shares.mean(0)
        out |= {name: float(shares[k]) for k, name in enumerate(_SHARES)}
        split_steps = float((self.shares[:, _SHARES.index("split_share")] * self.steps).sum())
        r_at = float(self.returns[:, Episode.REWARD_NAMES.index("R_at")].sum())
        out["R_at_per_split_step"] = r_at / split_steps if split_steps > 0 else 0.0
        held, spread, collapsed = self.groups.sum(0).tolist()
        out["group_spread"] = spread / held
        out["collapsed_share"] = collapsed / held
        out["comm_up_kB"] = float(kb.up.mean())
        out["comm_down_kB"] = float(kb.down.mean())
        out["comm_overall_kB"] = float(kb.total.mean())
        out["wall_time_s"] = self.wall_time_s
        return out


@dataclasses.dataclass(frozen=True)
class EvaluationResult:
    """Every evaluated method on the same ``episodes`` episodes of seed ``seed``."""

    episodes: int
    seed: int
    env: FMAConfig
    artifacts: dict[str, dict[str, Any] | None]  # identity of each given artifact, else None
    methods: dict[str, MethodResult]  # by method name, in evaluation order
    skipped: dict[str, str]  # method name -> why it was not evaluated (missing artifact)
    actions: str = "mean"  # how learned pi_s act: "mean" or "sampled" (rollout.ACTIONS)

    def to_dict(self) -> dict[str, Any]:
        """The ``metrics.json`` document (see ``docs/evaluation.md``)."""
        return {
            "schema": SCHEMA,
            "version": SCHEMA_VERSION,
            "episodes": self.episodes,
            "seed": self.seed,
            "actions": self.actions,
            "env": self.env.to_dict(),
            "artifacts": self.artifacts,
            "methods": {name: m.metrics() for name, m in self.methods.items()},
            "skipped": self.skipped,
        }


def step_shares(episode: Episode, env_config: FMAConfig) -> torch.Tensor:
    """``[B, 4]``: per episode, the shares of steps with R_f = 0, with the swarm split (some
    agent holds a pattern other than the largest formation), with mixed patterns, and with
    R_f = 0 while some held group is collapsed."""
    ok = episode.reward_of("R_f") == 0  # [T, B]
    pattern = episode.pattern  # [T, B, N]
    split = (pattern != max(env_config.formations)).any(-1)
    mixed = pattern.amin(-1) != pattern.amax(-1)
    ok_collapsed = ok & (episode.groups_of("collapsed") > 0)
    return torch.stack([ok, split, mixed, ok_collapsed], -1).double().mean(0)


def measure(
    m: Method,
    env_config: FMAConfig,
    rule: DivisionRule,
    policy: Policy,
    episodes: int,
    seed: int,
    device: str = "cpu",
) -> MethodResult:
    """Run ``episodes`` episodes of (``rule``, ``policy``) as one batch; reset with ``seed``."""
    start = time.perf_counter()
    env = FMAEnv(env_config, num_envs=episodes, device=device, seed=seed)
    episode = rollout(env, policy, rule, seed=seed)
    bits = episode.communication
    if env.device.type == "cuda":
        torch.cuda.synchronize(env.device)
    wall = time.perf_counter() - start
    return MethodResult(
        method=m,
        returns=episode.returns.to("cpu", torch.float64),
        events=episode.event_totals.to("cpu", torch.float64),
        communication=comm.Bits(up=bits.up.to("cpu"), down=bits.down.to("cpu")),
        steps=env_config.episode_length,
        wall_time_s=wall,
        shares=step_shares(episode, env_config).to("cpu", torch.float64),
        groups=episode.groups.sum(0).to("cpu", torch.float64),
    )


def evaluate_methods(
    artifacts: Artifacts,
    names: Sequence[str] = tuple(METHODS),
    episodes: int = 600,
    seed: int = 12345,
    device: str = "cpu",
    skip_missing: bool = False,
    actions: str = "mean",
    workers: int = 1,
    mp_context: multiprocessing.context.BaseContext | None = None,
) -> EvaluationResult:
    """Each method of ``names`` on the same ``episodes`` seeded episodes (one batch per method).

    The env configuration is the student's. A method whose artifact is not given
    (``Artifacts.imitate``, ``finetune_ce`` or ``finetune_il`` is None) raises the ConfigError of
    :func:`iamappo.evaluation.methods.build`, or with ``skip_missing`` is left out and listed in
    ``EvaluationResult.skipped``. A corrupt or mismatched artifact always raises
    CheckpointError. Raises ConfigError for an unknown name, ``episodes < 2``, ``workers < 1``,
    ``workers > 1`` on a device other than the CPU, or nothing left to evaluate.

    ``workers > 1`` measures the methods in up to that many processes of one torch thread each
    (:func:`init_worker`), started by ``mp_context`` (None: spawned), each method whole in one
    of them. Every method is still built here first, so that a missing or corrupt artifact is
    refused before any worker starts. The numbers are those of one process of one thread, to
    the bit: each method draws only from its own env's generator. At these batch sizes a
    rollout is bound by per-operation overhead, so a second thread in one process gains little
    where a second process cuts it to about 60 % (docs/benchmarks.md, "Evaluation in worker
    processes"). The first error a worker raises is raised here, and the methods not yet
    started are cancelled.
    """
    if episodes < 2:
        raise ConfigError(f"episodes={episodes}: a confidence interval needs >= 2 episodes")
    chosen = list(dict.fromkeys(method(n).name for n in names))
    if not chosen:
        raise ConfigError(f"names is empty: give some of {list(METHODS)}")
    if not is_int(workers) or workers < 1:
        raise ConfigError(f"workers={workers!r}: must be an int >= 1 (1: in this process)")
    if workers > 1 and torch.device(device).type != "cpu":
        raise ConfigError(
            f"workers={workers} with device={device!r}: workers are CPU processes; use "
            "workers=1 on an accelerator"
        )
    _, record = distill.load(artifacts.distill)
    env_config = FMAConfig.from_dict(record.env)
    identities = artifact_identities(artifacts)
    built: dict[str, tuple[DivisionRule, Policy]] = {}
    skipped: dict[str, str] = {}
    for name in chosen:
        try:
            built[name] = build(name, artifacts, device=device, actions=actions)
        except ConfigError as err:  # names are valid (checked above): an artifact is not given
            if not skip_missing:
                raise
            skipped[name] = str(err)
    if not built:
        raise ConfigError(f"no method could be evaluated: {skipped}")
    if workers == 1 or len(built) == 1:
        results = {
            name: measure(METHODS[name], env_config, *parts, episodes, seed, device)
            for name, parts in built.items()
        }
    else:
        run = functools.partial(_measure_built, artifacts, env_config, episodes, seed, actions)
        context = mp_context or multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(
            min(workers, len(built)), context, init_worker, (os.getpid(),)
        ) as pool:
            try:
                results = dict(zip(built, pool.map(run, built), strict=True))
            except BaseException:
                pool.shutdown(cancel_futures=True)
                raise
    return EvaluationResult(episodes, seed, env_config, identities, results, skipped, actions)


PR_SET_PDEATHSIG = 1
"""Linux's prctl option: the signal a process gets when its parent ends."""


def init_worker(parent: int) -> None:
    """The initializer of a helper process that measures or draws episodes (the workers of
    :func:`evaluate_methods`, the report's GIF), started by process ``parent``: one torch
    thread, its own CPU; on Linux it also ends when ``parent`` ends, killed or not, so that
    none is left holding what it inherited (a stage's lock)."""
    torch.set_num_threads(1)
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:  # the parent ended before the line above
            os._exit(1)


def _measure_built(
    artifacts: Artifacts,
    env_config: FMAConfig,
    episodes: int,
    seed: int,
    actions: str,
    name: str,
) -> MethodResult:
    """Method ``name`` built from ``artifacts`` and measured on the CPU, in a worker process."""
    rule, policy = build(name, artifacts, actions=actions)
    return measure(METHODS[name], env_config, rule, policy, episodes, seed)


def artifact_identities(artifacts: Artifacts) -> dict[str, dict[str, Any] | None]:
    """``{field: identity or None}`` of every artifact given (:meth:`Artifact.identity`, its
    files' sha256 checked)."""
    return {
        field: None if path is None else read_artifact(path).identity()
        for field, path in artifacts.given().items()
    }


# ---- files ----
def write(result: EvaluationResult, out_dir: str | Path) -> dict[str, Path]:
    """Write ``metrics.json``, ``metrics.csv``, ``metrics.md`` and the stage's record into
    ``out_dir``, each atomically; return the metrics files' paths by suffix. The document is
    validated before anything is written. Takes the lock of ``out_dir`` first, until the process
    exits (LockError if another process writes there)."""
    doc = result.to_dict()
    validate_metrics(doc)
    texts = (json.dumps(doc, indent=2) + "\n", metrics_csv(doc), metrics_markdown(doc))
    hold(out_dir)
    write_artifact(
        out_dir,
        stage=STAGE,
        kind="metrics",
        files={name: text.encode() for name, text in zip(FILES, texts, strict=True)},
        config=evaluation_config(
            result.episodes, result.seed, list(result.methods), result.actions
        ),
        upstream={k: v for k, v in result.artifacts.items() if v is not None},
        env=result.env.to_dict(),
        info={"skipped": result.skipped},
    )
    out = Path(out_dir)
    return {name.rsplit(".", 1)[1]: out / name for name in FILES}


def evaluation_config(
    episodes: int, seed: int, methods: Sequence[str], actions: str = "mean"
) -> dict[str, Any]:
    """What an evaluation's record binds to its metrics: episodes, seed, methods and how the
    learned policies acted."""
    return {"episodes": episodes, "seed": seed, "methods": list(methods), "actions": actions}


def read_metrics(evaluate_dir: str | Path) -> dict[str, Any]:
    """The validated ``metrics.json`` of an evaluate stage directory (its sha256 checked against
    the stage's record)."""
    record = read_artifact(evaluate_dir, stage=STAGE, kind="metrics")
    try:
        doc = json.loads(record.read("metrics.json"))
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{record.path / 'metrics.json'} is not valid JSON ({err})") from err
    validate_metrics(doc)
    return doc


def metrics_csv(doc: Mapping[str, Any]) -> str:
    """CSV text of a metrics document: a header, then one row per method."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["method", *TEXT_FIELDS, *METRIC_FIELDS])
    for name, row in doc["methods"].items():
        values = [row.get(k, "") for k in METRIC_FIELDS]  # version 3 lacks GROUP_FIELDS
        writer.writerow([name, *(row[k] for k in TEXT_FIELDS), *values])
    return buffer.getvalue()


def metrics_markdown(doc: Mapping[str, Any]) -> str:
    """A markdown table of a metrics document, one row per method (values per episode)."""
    head = (
        "| method | R/step (±95 % CI) | R/episode (±95 % CI) | R_f | R_a | R_e | R_at "
        "| collisions | disconnections | out of area | switches | up kB | down kB | overall kB "
        "| wall s |"
    )
    lines = [
        f"{doc['episodes']} episodes, seed {doc['seed']}; per-episode means unless marked.",
        "",
        head,
        "|" + "---|" * head.count(" |"),
    ]
    for name, m in doc["methods"].items():
        cells = [
            name,
            f"{m['R_per_step']:.3f} ± {m['R_per_step_ci95']:.3f}",
            f"{m['R_per_episode']:.1f} ± {m['R_per_episode_ci95']:.1f}",
            *(f"{m[k]:.1f}" for k in ("R_f", "R_a", "R_e", "R_at")),
            *(f"{m[k]:.2f}" for k in EVENTS),
            *(f"{m[k]:.2f}" for k in ("comm_up_kB", "comm_down_kB", "comm_overall_kB")),
            f"{m['wall_time_s']:.1f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def validate_metrics(doc: Any) -> None:
    """Check a loaded ``metrics.json`` against schema ``iamappo-metrics`` version 4 (or 3,
    which lacks :data:`GROUP_FIELDS`).

    Raises ValueError naming the offending key (e.g. ``methods.CE.R_per_episode_ci95``) if a
    required key is missing, a value has the wrong type, a number is not finite, a CI half-width,
    an event count or a communication figure is negative, or ``env`` is not a valid FMAConfig.
    """
    _expect(isinstance(doc, dict), "metrics.json", "must be a JSON object")
    for key in (
        "schema",
        "version",
        "episodes",
        "seed",
        "actions",
        "env",
        "artifacts",
        "methods",
        "skipped",
    ):
        _expect(key in doc, key, "is missing")
    _expect(doc["schema"] == SCHEMA, "schema", f"is {doc['schema']!r}, expected {SCHEMA!r}")
    _expect(
        doc["version"] in READ_VERSIONS and is_int(doc["version"]),
        "version",
        f"is {doc['version']!r}; this code reads versions {list(READ_VERSIONS)} (evaluate the "
        "run again: `iamappo evaluate`)",
    )
    _expect(is_int(doc["episodes"]) and doc["episodes"] >= 2, "episodes", "must be an int >= 2")
    _expect(is_int(doc["seed"]), "seed", "must be an int")
    _expect(doc["actions"] in ACTIONS, "actions", f"must be one of {ACTIONS}")
    _expect(isinstance(doc["env"], dict), "env", "must be an object (FMAConfig.to_dict())")
    try:
        FMAConfig.from_dict(doc["env"])
    except (ValueError, TypeError) as err:
        raise ValueError(f"metrics.json: env is not a valid FMAConfig: {err}") from err
    _validate_artifacts(doc["artifacts"])
    methods = doc["methods"]
    _expect(isinstance(methods, dict) and methods, "methods", "must be a non-empty object")
    for name, row in methods.items():
        _expect(name in METHODS, f"methods.{name}", f"is not a method; expected {list(METHODS)}")
        _validate_method(name, row, doc["version"])
    skipped = doc["skipped"]
    _expect(isinstance(skipped, dict), "skipped", "must be an object")
    for name, why in skipped.items():
        _expect(isinstance(why, str), f"skipped.{name}", "must be a string")


def _validate_artifacts(artifacts: Any) -> None:
    _expect(isinstance(artifacts, dict), "artifacts", "must be an object")
    for field in ARTIFACT_FIELDS:
        key = f"artifacts.{field}"
        _expect(field in artifacts, key, "is missing")
        identity = artifacts[field]
        if identity is None and field != "distill":
            continue
        _expect(isinstance(identity, dict), key, "must be an artifact identity object")
        for part in ("stage", "kind"):
            _expect(isinstance(identity.get(part), str), f"{key}.{part}", "must be a string")
        _expect(isinstance(identity.get("files"), dict), f"{key}.files", "must be an object")


def _validate_method(name: str, row: Any, version: int) -> None:
    prefix = f"methods.{name}"
    _expect(isinstance(row, dict), prefix, "must be an object")
    for key in TEXT_FIELDS:
        _expect(key in row, f"{prefix}.{key}", "is missing")
        _expect(isinstance(row[key], str), f"{prefix}.{key}", "must be a string")
    for key in METRIC_FIELDS:
        if version < 4 and key in GROUP_FIELDS:
            continue
        where = f"{prefix}.{key}"
        _expect(key in row, where, "is missing")
        value = row[key]
        _expect(is_number(value), where, f"must be a number, got {value!r}")
        _expect(math.isfinite(value), where, f"is {value}: must be finite")
        if key.endswith("_ci95") or key.startswith("comm_") or key in _NON_NEGATIVE:
            _expect(value >= 0, where, f"is {value}: must be >= 0")
        if key in _SHARES or key == "collapsed_share":
            _expect(0 <= value <= 1, where, f"is {value}: a share must be in [0, 1]")


def _expect(ok: bool, key: str, problem: str) -> None:
    if not ok:
        raise ValueError(f"metrics.json: {key} {problem}")
