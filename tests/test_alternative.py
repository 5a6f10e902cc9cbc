"""Alternative training (stage 4) and the six methods as compositions of the stages' artifacts."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from iamappo.common.artifact import artifact_id, save_actor
from iamappo.common.checkpoint import CheckpointError
from iamappo.common.networks import GaussianActor
from iamappo.env.config import ConfigError, FMAConfig
from iamappo.env.fma import FMAEnv
from iamappo.evaluation.methods import METHODS, Artifacts, build, method
from iamappo.hierarchy.rollout import rollout
from iamappo.hierarchy.rules import (
    CentralRule,
    DivisionPolicy,
    LeaderFollowerRule,
    LearnedRule,
    RandomRule,
    division_feature_dim,
)
from iamappo.mappo.config import MAPPOConfig
from iamappo.stages.distill import load_student
from iamappo.stages.finetune import FinetuneConfig, at_reward, finetune, load_finetuned
from iamappo.stages.imitate import load_division, save_division

ENV = FMAConfig(episode_length=10)
TINY = MAPPOConfig(
    num_envs=4,
    rollout_steps=5,
    total_env_steps=60,
    update_epochs=2,
    num_minibatches=2,
    checkpoint_every=1,
)


pytestmark = pytest.mark.usefixtures("one_thread")


def make_student(path: Path, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    actor = GaussianActor(ENV.team_obs_dim, 2, (16, 16), init_log_std=-0.5)
    return save_actor(path, actor, {"stage": "student", "env": ENV.to_dict(), "teachers": {}})


def make_division(path: Path, student: Path, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    pi_f = DivisionPolicy(
        division_feature_dim(ENV.num_agents, ENV.num_formations), ENV.num_formations, (16,)
    )
    save_division(path, pi_f, {"stage": "imitation", "upstream": artifact_id(student)})
    return path


def config(division: str, **kw) -> FinetuneConfig:
    return FinetuneConfig(division=division, mappo=TINY, **kw)


def test_at_reward_adds_R_at_to_R_per_env() -> None:
    env = FMAEnv(ENV, num_envs=6, seed=3)
    pattern = torch.tensor([[8] * 8, [4] * 8, [8] * 4 + [4] * 4] * 2)
    result = env.step(torch.rand(6, 8, 2) * 2 - 1, pattern)
    terms = result.reward
    assert bool((terms.alternative < 0).any())  # two groups present: R_at is not trivially 0
    combined = at_reward("R+R_at", w_at=2.0)(terms).sum(-1)
    torch.testing.assert_close(combined, terms.total + 2.0 * terms.alternative)
    torch.testing.assert_close(at_reward("R_at")(terms).sum(-1), terms.alternative)


def test_finetune_under_il_leaves_pi_f_untouched_and_moves_pi_s(tmp_path: Path) -> None:
    student = make_student(tmp_path / "student")
    division = make_division(tmp_path / "division", student)
    before = {k: v.clone() for k, v in load_division(division)[0].state_dict().items()}

    seen: list[LearnedRule] = []
    original = LearnedRule.__call__

    def spy(self, env):
        seen.append(self)
        return original(self, env)

    LearnedRule.__call__ = spy
    try:
        out = finetune(config("il"), student, tmp_path / "ia", division, progress=False)
    finally:
        LearnedRule.__call__ = original
    assert seen, "the learned rule was not used to pick patterns"
    for p in seen[0].policy.parameters():
        assert p.grad is None and not p.requires_grad
    after = dict(seen[0].policy.state_dict())
    for key, value in before.items():
        assert torch.equal(after[key], value), key
    tuned, meta = load_finetuned(out, student, division)
    original_actor = load_student(student)[0].state_dict()
    changed = any(
        not torch.equal(v, original_actor[k]) for k, v in tuned.state_dict().items() if "mean" in k
    )
    assert changed, "fine-tuning did not move pi_s"
    assert meta["finetune"]["division"] == "il"
    assert (out / "metrics.csv").read_text().splitlines()[0].count("episode/R_at") == 1


def test_finetuned_artifact_refuses_another_student_or_pi_f(tmp_path: Path) -> None:
    student = make_student(tmp_path / "student")
    division = make_division(tmp_path / "division", student)
    out = finetune(config("il"), student, tmp_path / "ia", division, progress=False)
    other = make_student(tmp_path / "other", seed=1)
    with pytest.raises(CheckpointError, match="fine-tuned from student"):
        load_finetuned(out, other)
    other_division = make_division(tmp_path / "division2", student, seed=1)
    with pytest.raises(CheckpointError, match="fine-tuned under pi_f"):
        load_finetuned(out, student, other_division)
    # pi_f imitated under another student is refused before any training
    with pytest.raises(CheckpointError, match="another low-level policy"):
        finetune(config("il"), other, tmp_path / "ia2", division, progress=False)


def test_finetune_refuses_bad_configs(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="division"):
        FinetuneConfig(division="lf")
    with pytest.raises(ConfigError, match="reward"):
        FinetuneConfig(reward="R_f")
    with pytest.raises(ConfigError, match="w_at"):
        FinetuneConfig(w_at=-1.0)
    with pytest.raises(ConfigError, match="unknown FinetuneConfig field"):
        FinetuneConfig.from_dict({"divison": "ce"})
    student = make_student(tmp_path / "student")
    with pytest.raises(ConfigError, match="division_dir"):
        finetune(config("il"), student, tmp_path / "x", None, progress=False)
    c = config("ce", w_at=0.5)
    assert FinetuneConfig.from_dict(c.to_dict()) == c
    # a partial mappo section (the CLI's mappo.k=v) keeps the fine-tuning defaults
    partial = FinetuneConfig.from_dict({"mappo": {"total_env_steps": 1000}})
    assert partial.mappo.total_env_steps == 1000
    assert not partial.mappo.learn_std and not partial.mappo.update_obs_norm
    assert partial.mappo.init_log_std == FinetuneConfig().mappo.init_log_std


def test_the_six_methods_compose_the_right_parts(tmp_path: Path) -> None:
    student = make_student(tmp_path / "student")
    division = make_division(tmp_path / "division", student)
    at_ce = finetune(config("ce"), student, tmp_path / "at", progress=False)
    at_il = finetune(config("il"), student, tmp_path / "ia", division, progress=False)
    artifacts = Artifacts(student=student, division=division, at_ce=at_ce, at_il=at_il)
    kinds = {
        "RAN": RandomRule,
        "CE": CentralRule,
        "AT": CentralRule,
        "LF": LeaderFollowerRule,
        "IL": LearnedRule,
        "IA": LearnedRule,
    }
    assert list(METHODS) == list(kinds)
    env = FMAEnv(ENV, num_envs=3, seed=0)
    actions = {}
    for name, kind in kinds.items():
        rule, policy = build(name, artifacts)
        assert isinstance(rule, kind), name
        episode = rollout(env, policy, rule, seed=5)
        assert episode.reward.shape == (ENV.episode_length, 3, 5)
        env.reset(5)
        actions[name] = policy(env, env.state.pattern)
    # distilled methods act alike on the same state; fine-tuned ones act as their own pi_s
    torch.testing.assert_close(actions["CE"], actions["IL"])
    assert not torch.allclose(actions["CE"], actions["AT"])
    assert not torch.allclose(actions["AT"], actions["IA"])
    swapped = dataclasses.replace(artifacts, at_ce=at_il, at_il=at_ce)
    with pytest.raises(CheckpointError, match="fine-tuned under division 'il', not 'ce'"):
        build("AT", swapped)
    assert method("ia-mappo").name == "IA"
    with pytest.raises(ValueError, match="expected one of"):
        method("XX")
    with pytest.raises(ValueError, match="needs the at_il artifact"):
        build("IA", dataclasses.replace(artifacts, at_il=None))
