"""The six methods of the paper (SPEC, "The six methods") as named compositions.

A method is a division rule (who picks each agent's pattern every step) and a low-level policy
(pi_s, distilled or fine-tuned):

    RAN  random division         + distilled pi_s
    CE   central rule pi_f*      + distilled pi_s
    AT   central rule pi_f*      + pi_s fine-tuned under CE
    LF   leader-follower pi_f*'  + distilled pi_s
    IL   imitated pi_f           + distilled pi_s
    IA   imitated pi_f           + pi_s fine-tuned under IL
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from iamappo.common.artifact import artifact_id
from iamappo.hierarchy.rollout import Policy
from iamappo.hierarchy.rules import DivisionRule, LearnedRule, make_rule
from iamappo.stages.distill import load_student
from iamappo.stages.finetune import load_finetuned
from iamappo.stages.imitate import load_division
from iamappo.stages.teacher import actor_policy


@dataclasses.dataclass(frozen=True)
class Method:
    """A method's parts by name: its division rule and which pi_s it acts with."""

    name: str
    division: str  # "ran", "ce", "lf" or "il"
    policy: str  # "student", "at_ce" or "at_il"
    paper_row: str  # its row in the paper's Table III


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("RAN", "ran", "student", "CE/RAN-MAPPO"),
        Method("CE", "ce", "student", "CE/RAN-MAPPO"),
        Method("AT", "ce", "at_ce", "AT-MAPPO"),
        Method("LF", "lf", "student", "LF-MAPPO"),
        Method("IL", "il", "student", "IL-MAPPO"),
        Method("IA", "il", "at_il", "IA-MAPPO"),
    )
}


@dataclasses.dataclass(frozen=True)
class Artifacts:
    """Where each stage's artifact lives; a method needs only the ones it uses."""

    student: Path
    division: Path | None = None
    at_ce: Path | None = None
    at_il: Path | None = None

    @classmethod
    def in_run(cls, root: str | Path) -> Artifacts:
        """The artifacts of a directory laid out as a reproduce run (one dir per stage)."""
        root = Path(root)
        return cls(root / "student", root / "division", root / "at_ce", root / "at_il")


def method(name: str) -> Method:
    """The method called ``name`` (case-insensitive; ``IA-MAPPO`` works too)."""
    key = name.upper().removesuffix("-MAPPO")
    if key not in METHODS:
        raise ValueError(f"method {name!r}: expected one of {list(METHODS)}")
    return METHODS[key]


def build(name: str, artifacts: Artifacts, device: str = "cpu") -> tuple[DivisionRule, Policy]:
    """(division rule, low-level policy) of a method, loaded from the stages' artifacts.

    Every call builds a fresh rule (the leader-follower rule keeps per-episode memory).
    Upstream links are checked: pi_f against the student, fine-tuned policies against both.
    """
    m = method(name)
    needed = {"il": "division", "at_ce": "at_ce", "at_il": "at_il"}
    for part in (m.division, m.policy):
        field = needed.get(part)
        if field is not None and getattr(artifacts, field) is None:
            raise ValueError(f"method {m.name} needs the {field} artifact (Artifacts.{field})")
    if m.division == "il":
        pi_f, _ = load_division(
            artifacts.division, expected_upstream=artifact_id(artifacts.student), device=device
        )
        rule: DivisionRule = LearnedRule(pi_f)
    else:
        rule = make_rule(m.division)
    if m.policy == "student":
        actor, _ = load_student(artifacts.student, device=device)
    else:
        tuned = artifacts.at_ce if m.policy == "at_ce" else artifacts.at_il
        under = artifacts.division if m.policy == "at_il" else None
        rule_name = "ce" if m.policy == "at_ce" else "il"
        actor, _ = load_finetuned(tuned, artifacts.student, under, device, division=rule_name)
    return rule, actor_policy(actor)
