"""The six methods of the paper (its Table I) as named compositions.

A method is a division rule (who picks each agent's pattern every step) and a low-level policy
pi_s, distilled (stage ``distill``) or fine-tuned (stage ``finetune`` under CE or under pi_f):

    RAN  random division         + distilled pi_s
    CE   central rule pi_f*      + distilled pi_s
    AT   central rule pi_f*      + pi_s fine-tuned under CE
    LF   leader-follower pi_f*'  + distilled pi_s
    IL   imitated pi_f           + distilled pi_s
    IA   imitated pi_f           + pi_s fine-tuned under IL

and the two baselines a learned method must beat, the scripted controller of
:mod:`iamappo.env.heuristic` acting under the same division rules:

    Scripted-CE  central rule pi_f*  + the scripted controller
    Scripted-IL  imitated pi_f       + the scripted controller

and the baseline of pi_f, what imitation learning adds beside IL:

    Local        the central rule at each agent's own estimate of beta (no network, the
                 communication of pi_f) + distilled pi_s
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from iamappo.common.artifact import RECORD
from iamappo.common.errors import ConfigError
from iamappo.hierarchy.rollout import Policy, actor_policy, heuristic_policy
from iamappo.hierarchy.rules import DivisionRule, LearnedRule, make_rule
from iamappo.stages import distill, finetune, imitate
from iamappo.stages.finetune import PICKS


@dataclasses.dataclass(frozen=True)
class Method:
    """A method's parts by name: its division rule and which pi_s it acts with."""

    name: str
    rule: str  # the division rule: "ran", "ce", "lf", "local" or "il" (pi_f)
    policy: str  # what acts: "scripted", or the pi_s artifact "distill", "finetune_ce", ...
    paper_row: str  # its row in the paper's Table III ("-": none)


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("RAN", "ran", "distill", "CE/RAN-MAPPO"),
        Method("CE", "ce", "distill", "CE/RAN-MAPPO"),
        Method("AT", "ce", "finetune_ce", "AT-MAPPO"),
        Method("LF", "lf", "distill", "LF-MAPPO"),
        Method("IL", "il", "distill", "IL-MAPPO"),
        Method("IA", "il", "finetune_il", "IA-MAPPO"),
        Method("Scripted-CE", "ce", "scripted", "-"),
        Method("Scripted-IL", "il", "scripted", "-"),
        Method("Local", "local", "distill", "-"),
    )
}
PAPER_METHODS = ("RAN", "CE", "AT", "LF", "IL", "IA")
"""The six methods of the paper's Table I; the other :data:`METHODS` are baselines."""
_BY_KEY = {name.upper(): name for name in METHODS}


@dataclasses.dataclass(frozen=True)
class Artifacts:
    """Where each stage's artifact lives, by stage directory name; a method needs only the ones
    it uses."""

    distill: Path
    imitate: Path | None = None
    finetune_ce: Path | None = None
    """AT's pi_s: pi_s fine-tuned under the central rule (a ``finetune`` artifact of rule
    ``ce``)."""
    finetune_il: Path | None = None
    """IA's pi_s: pi_s fine-tuned under pi_f (a ``finetune`` artifact of rule ``il``)."""

    @classmethod
    def in_run(cls, root: str | Path) -> Artifacts:
        """The artifacts of a directory laid out as a reproduce run (one dir per stage); IA's
        pi_s is stage ``select_il``'s where the run has that stage's record (IA's fine-tuning
        with AT's pi_s as a candidate), else ``finetune_il``'s; AT's is stage ``select_ce``'s
        where the run has that stage's record (two AT fine-tunings), else ``finetune_ce``'s.

        A stage other than ``distill`` whose directory the run lacks (a run stopped before it,
        or a sweep cell of distillation only) is None, so the methods that need it are refused
        or skipped by name while the others still evaluate."""
        root = Path(root)
        dirs = {f.name: f.name for f in dataclasses.fields(cls) if f.name != "distill"}
        for field, pick in PICKS.items():
            if (root / pick / RECORD).is_file():
                dirs[field] = pick
        optional = {
            field: root / name if (root / name).is_dir() else None for field, name in dirs.items()
        }
        return cls(root / "distill", **optional)

    def given(self) -> dict[str, Path | None]:
        """Every field by name, None where not given."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def method(name: str) -> Method:
    """The method called ``name`` (case-insensitive; ``IA-MAPPO`` works too)."""
    key = name.upper().removesuffix("-MAPPO")
    if key not in _BY_KEY:
        raise ConfigError(f"method {name!r}: expected one of {list(METHODS)}")
    return METHODS[_BY_KEY[key]]


def build(
    name: str, artifacts: Artifacts, device: str = "cpu", actions: str = "mean"
) -> tuple[DivisionRule, Policy]:
    """(division rule, low-level policy) of a method, loaded from the stages' artifacts; a
    learned pi_s takes its mean action, or samples it (``actions``, see ``rollout.ACTIONS``).

    Every call builds a fresh rule (the leader-follower rule keeps per-episode memory).
    Upstream links are checked: pi_f against the student, fine-tuned policies against both.
    """
    m = method(name)
    needed = ([] if m.policy == "scripted" else [m.policy]) + (
        ["imitate"] if m.rule == "il" else []
    )
    for field in needed:
        if getattr(artifacts, field) is None:
            raise ConfigError(
                f"method {m.name} needs the {field} artifact (Artifacts.{field}; in a run "
                f"directory, its {field} stage: run it with `iamappo reproduce`)"
            )
    if m.rule == "il":
        pi_f, _ = imitate.load(artifacts.imitate, artifacts.distill, device=device)
        rule: DivisionRule = LearnedRule(pi_f)
    else:
        rule = make_rule(m.rule)
    if m.policy == "scripted":
        return rule, heuristic_policy
    if m.policy == "distill":
        actor, _ = distill.load(artifacts.distill, device=device)
    else:
        under = m.policy.removeprefix("finetune_")
        actor, _ = finetune.load(
            getattr(artifacts, m.policy),
            artifacts.distill,
            artifacts.imitate if under == "il" else None,
            rule=under,
            device=device,
        )
    return rule, actor_policy(actor, actions)
