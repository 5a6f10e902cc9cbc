"""Stage finetune (alternative training) and the six methods as compositions of the stages'
artifacts."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from iamappo.common.artifact import WEIGHTS, read_artifact, state_bytes, write_artifact
from iamappo.common.errors import CheckpointError, ConfigError
from iamappo.common.networks import GaussianActor
from iamappo.common.runlog import read_csv
from iamappo.env.config import FMAConfig
from iamappo.env.fma import FMAEnv
from iamappo.evaluation.methods import METHODS, Artifacts, build, method
from iamappo.hierarchy.rollout import rollout
from iamappo.hierarchy.rules import (
    CentralRule,
    DivisionPolicy,
    LeaderFollowerRule,
    LearnedRule,
    LocalRule,
    RandomRule,
    division_feature_dim,
)
from iamappo.mappo.config import MAPPOConfig
from iamappo.stages import distill, finetune, imitate
from iamappo.stages.distill import DistillConfig
from iamappo.stages.finetune import FinetuneConfig, at_reward
from iamappo.stages.imitate import ImitateConfig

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
    """A distill artifact: pi_s an untrained GaussianActor."""
    torch.manual_seed(seed)
    actor = GaussianActor(ENV.team_obs_dim, 2, (16, 16), init_log_std=-0.5)
    write_artifact(
        path,
        stage="distill",
        kind="actor",
        files={WEIGHTS: state_bytes(actor)},
        config=DistillConfig().to_dict(),
        upstream={},
        env=ENV.to_dict(),
        network=actor.spec(),
    )
    return path


def make_pi_f(path: Path, student: Path, seed: int = 0) -> Path:
    """An imitate artifact: an untrained pi_f, recorded as imitated under ``student``."""
    torch.manual_seed(seed)
    pi_f = DivisionPolicy(
        division_feature_dim(ENV.num_agents, ENV.num_formations), ENV.num_formations, (16,)
    )
    write_artifact(
        path,
        stage="imitate",
        kind="division_policy",
        files={WEIGHTS: state_bytes(pi_f)},
        config=ImitateConfig().to_dict(),
        upstream={"distill": read_artifact(student).identity()},
        env=ENV.to_dict(),
        network=pi_f.spec(),
    )
    return path


def config(rule: str, **kw) -> FinetuneConfig:
    return FinetuneConfig(rule=rule, mappo=TINY, **kw)


def test_at_reward_adds_R_at_to_R_per_env() -> None:
    env = FMAEnv(ENV, num_envs=6, seed=3)
    pattern = torch.tensor([[8] * 8, [4] * 8, [8] * 4 + [4] * 4] * 2)
    result = env.step(torch.rand(6, 8, 2) * 2 - 1, pattern)
    terms = result.reward
    assert bool((terms.alternative < 0).any())  # two groups present: R_at is not trivially 0
    combined = at_reward("R+R_at", w_at=2.0)(terms).sum(-1)
    torch.testing.assert_close(combined, terms.total + 2.0 * terms.alternative)
    torch.testing.assert_close(at_reward("R_at")(terms).sum(-1), terms.alternative)
    shaped = at_reward("R+R_at+shape", w_at=2.0)(terms).sum(-1)
    assert bool((terms.shape < 0).all())  # random positions: no group is exactly its template
    torch.testing.assert_close(shaped, combined + terms.shape.sum(-1))
    heavier = at_reward("R+R_at+shape", w_at=2.0, shape_weight=3.0)(terms).sum(-1)
    torch.testing.assert_close(heavier, combined + 3.0 * terms.shape.sum(-1))
    assert torch.equal(at_reward("R+R_at", w_at=2.0, shape_weight=3.0)(terms).sum(-1), combined)
    assert bool((terms.slot < 0).all())  # random positions: no agent on its own vertex
    slotted = at_reward("R+R_at+shape", w_at=2.0, slot_weight=0.5)(terms)
    torch.testing.assert_close(
        slotted, at_reward("R+R_at+shape", w_at=2.0)(terms) + 0.5 * terms.slot
    )
    assert torch.equal(at_reward("R+R_at", w_at=2.0, slot_weight=0.0)(terms).sum(-1), combined)
    # +edge: R_a as if the edge (r_T = 8 m) were edge_margin closer, by hand on set radii
    torch.testing.assert_close(terms.radius, result.final_state.p.norm(dim=-1))
    radius = torch.tensor([6.4, 7.1, 7.6, 8.3, 9.0, 20.0, 0.0, 7.0]).expand(6, 8)
    terms = dataclasses.replace(terms, radius=radius)
    edged = at_reward("R+R_at+shape+edge", 2.0, ENV, edge_margin=1.0)(terms)
    charged = [0.0, *(-0.3 * math.exp(0.5 * r) for r in (7.1, 7.6, 8.3, 9.0)), -100.0, 0.0, 0.0]
    expected = at_reward("R+R_at+shape", w_at=2.0)(terms) + torch.tensor(charged)
    torch.testing.assert_close(edged, expected)
    wider = at_reward("R+R_at+shape+edge", 2.0, ENV, edge_margin=1.5)(terms) - expected
    torch.testing.assert_close(wider[:, 0], torch.zeros(6))  # 6.4 m: inside 6.5 still
    torch.testing.assert_close(wider[:, 7], torch.full((6,), -0.3 * math.exp(3.5)))
    with pytest.raises(ValueError, match="env_config"):
        at_reward("R+R_at+shape+edge")
    with pytest.raises(ConfigError, match="edge_margin"):
        FinetuneConfig(edge_margin=0.0)
    with pytest.raises(ConfigError, match="shape_weight"):
        FinetuneConfig(shape_weight=0.0)
    with pytest.raises(ConfigError, match="slot_weight"):
        FinetuneConfig(slot_weight=-1.0)


def test_finetune_under_il_leaves_pi_f_untouched_and_moves_pi_s(tmp_path: Path) -> None:
    student = make_student(tmp_path / "student")
    pi_f_dir = make_pi_f(tmp_path / "imitate", student)
    before = {k: v.clone() for k, v in imitate.load(pi_f_dir)[0].state_dict().items()}

    seen: list[LearnedRule] = []
    original = LearnedRule.__call__

    def spy(self, env):
        seen.append(self)
        return original(self, env)

    LearnedRule.__call__ = spy
    try:
        out = finetune.train(config("il"), student, tmp_path / "ia", pi_f_dir, progress=False)
    finally:
        LearnedRule.__call__ = original
    assert seen, "the learned rule was not used to pick patterns"
    for p in seen[0].policy.parameters():
        assert p.grad is None and not p.requires_grad
    after = dict(seen[0].policy.state_dict())
    for key, value in before.items():
        assert torch.equal(after[key], value), key
    tuned, record = finetune.load(out, student, pi_f_dir, rule="il")
    original_actor = distill.load(student)[0].state_dict()
    changed = any(
        not torch.equal(v, original_actor[k]) for k, v in tuned.state_dict().items() if "mean" in k
    )
    assert changed, "fine-tuning did not move pi_s"
    assert record.stage == "finetune" and record.kind == "actor"
    assert record.config == config("il").to_dict()  # as given: what the cache compares
    assert record.network["hidden_sizes"] == [16, 16]  # the actor is pi_s's network
    assert record.upstream == {
        "distill": read_artifact(student).identity(),
        "imitate": read_artifact(pi_f_dir).identity(),
    }
    assert (out / "metrics.csv").read_text().splitlines()[0].count("episode/R_at") == 1


def test_finetuned_artifact_refuses_another_student_or_pi_f(tmp_path: Path) -> None:
    student = make_student(tmp_path / "student")
    pi_f_dir = make_pi_f(tmp_path / "imitate", student)
    out = finetune.train(config("il"), student, tmp_path / "ia", pi_f_dir, progress=False)
    other = make_student(tmp_path / "other", seed=1)
    with pytest.raises(CheckpointError, match=r"fine-tuned from\) given is not the one recorded"):
        finetune.load(out, other)
    other_pi_f = make_pi_f(tmp_path / "imitate2", student, seed=1)
    with pytest.raises(CheckpointError, match=r"fine-tuned under\) given is not the one recorded"):
        finetune.load(out, student, other_pi_f)
    with pytest.raises(CheckpointError, match="fine-tuned under rule 'il', not 'ce'"):
        finetune.load(out, rule="ce")
    # pi_f imitated under another student is refused before any training
    with pytest.raises(CheckpointError, match="low-level policy"):
        finetune.train(config("il"), other, tmp_path / "ia2", pi_f_dir, progress=False)
    assert not (tmp_path / "ia2").exists()


def test_selection_keeps_the_actor_that_scores_best_on_its_own_episodes(tmp_path: Path) -> None:
    student = make_student(tmp_path / "student")
    last = finetune.train(config("ce"), student, tmp_path / "last", progress=False)
    chosen = config("ce", select_every=1, select_episodes=3)
    out = finetune.train(chosen, student, tmp_path / "chosen", progress=False)
    score = finetune.selection_score(ENV, CentralRule(), 3, finetune.SELECT_SEED + TINY.seed)
    actor = finetune.load(out, student, rule="ce")[0]
    state = torch.get_rng_state()
    first = score(actor)
    assert score(actor) == first  # the same episodes
    assert torch.equal(torch.get_rng_state(), state)  # and no draw on torch's own RNG
    rows = read_csv(tmp_path / "chosen" / "metrics.csv")
    assert len(rows["select/R"]) == TINY.num_iterations  # one score after every iteration
    selected = read_artifact(out).info["selected"]
    assert first == selected["score"] >= max(rows["select/R"])
    assert 0 <= selected["step"] <= TINY.num_iterations
    # the training is the same run: its last iterate is the unselected artifact
    assert rows["loss/policy"] == read_csv(tmp_path / "last" / "metrics.csv")["loss/policy"]
    assert score(finetune.load(last, student, rule="ce")[0]) == rows["select/R"][-1]


def test_finetune_refuses_bad_configs(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"FinetuneConfig\.rule='lf'"):
        FinetuneConfig(rule="lf")
    with pytest.raises(ConfigError, match="reward"):
        FinetuneConfig(reward="R_f")
    with pytest.raises(ConfigError, match="w_at"):
        FinetuneConfig(w_at=-1.0)
    with pytest.raises(ConfigError, match="select_every"):
        FinetuneConfig(select_every=-1)
    with pytest.raises(ConfigError, match="select_episodes"):
        FinetuneConfig(select_episodes=0)
    with pytest.raises(ConfigError, match=r"select_restart.*select_every > 0"):
        FinetuneConfig(select_restart=True)
    with pytest.raises(ConfigError, match="unknown FinetuneConfig field"):
        FinetuneConfig.from_dict({"division": "ce"})  # renamed: rule
    student = make_student(tmp_path / "student")
    with pytest.raises(ConfigError, match="imitate_dir"):
        finetune.train(config("il"), student, tmp_path / "x", None, progress=False)
    c = config("ce", w_at=0.5)
    assert FinetuneConfig.from_dict(c.to_dict()) == c
    # a partial mappo section (the CLI's mappo.k=v) keeps the fine-tuning defaults
    partial = FinetuneConfig.from_dict({"mappo": {"total_env_steps": 1000}})
    assert partial.mappo.total_env_steps == 1000
    assert not partial.mappo.learn_std and not partial.mappo.update_obs_norm
    assert partial.mappo.init_log_std == FinetuneConfig().mappo.init_log_std


def test_finetune_with_actor_id_starts_from_pi_s_and_learns_each_agents_own_weights(
    tmp_path: Path,
) -> None:
    student = make_student(tmp_path / "student")
    pi_s = distill.load(student)[0]
    env = FMAEnv(ENV, num_envs=3, seed=4)
    obs = env.observe_team(env.state.pattern)[0]
    # with a vanishing learning rate the run ends where it starts: pi_s, widened
    still = FinetuneConfig(
        rule="ce", mappo=TINY.replace(actor_id=True, actor_lr=1e-12, update_obs_norm=False)
    )
    held, _ = finetune.load(finetune.train(still, student, tmp_path / "still", progress=False))
    with torch.no_grad():
        torch.testing.assert_close(held(obs), pi_s(obs))
    assert held.own_id == ENV.num_agents
    widened = FinetuneConfig(rule="ce", mappo=TINY.replace(actor_id=True))
    out = finetune.train(widened, student, tmp_path / "at", progress=False)
    tuned, record = finetune.load(out, student, rule="ce")
    assert record.network == pi_s.spec() | {"own_id": ENV.num_agents}
    assert tuned.mean.net[0].weight[:, -ENV.num_agents :].abs().amax() > 0  # it learns them
    rule, policy = build("AT", Artifacts(distill=student, finetune_ce=out))
    assert rollout(env, policy, rule, seed=5).reward.shape == (ENV.episode_length, 3, 5)


def test_ia_fine_tuning_can_start_from_at_and_records_it(tmp_path: Path) -> None:
    student = make_student(tmp_path / "student")
    pi_f_dir = make_pi_f(tmp_path / "imitate", student)
    at = finetune.train(config("ce"), student, tmp_path / "at", progress=False)
    at_actor = finetune.load(at, student, rule="ce")[0]
    env = FMAEnv(ENV, num_envs=3, seed=4)
    obs = env.observe_team(env.state.pattern)[0]
    # a vanishing learning rate ends where it starts: AT's actor, widened by the identity
    still = FinetuneConfig(
        rule="il",
        from_at="start",
        mappo=TINY.replace(actor_id=True, actor_lr=1e-12, update_obs_norm=False),
    )
    out = finetune.train(still, student, tmp_path / "ia", pi_f_dir, progress=False, at_dir=at)
    held, record = finetune.load(out, student, pi_f_dir, rule="il")
    with torch.no_grad():
        torch.testing.assert_close(held(obs), at_actor(obs))
        assert not torch.allclose(at_actor(obs), distill.load(student)[0](obs))  # AT moved it
    assert record.upstream["finetune_ce"] == read_artifact(at).identity()
    assert set(record.upstream) == {"distill", "imitate", "finetune_ce"}
    # an AT actor that has the identity already is not widened twice, nor dropped
    identity = TINY.replace(actor_id=True)
    at_id = finetune.train(
        FinetuneConfig(rule="ce", mappo=identity), student, tmp_path / "at_id", progress=False
    )
    with_id = FinetuneConfig(rule="il", from_at="start", mappo=identity)
    again = finetune.train(with_id, student, tmp_path / "ia2", pi_f_dir, False, False, at_id)
    assert read_artifact(again).network == read_artifact(at_id).network
    without = config("il", from_at="start")
    with pytest.raises(ConfigError, match=r"mappo\.actor_id=false.*set mappo\.actor_id=true"):
        finetune.train(without, student, tmp_path / "ia3", pi_f_dir, False, False, at_id)
    with pytest.raises(ConfigError, match="need the AT run's directory"):
        finetune.train(without, student, tmp_path / "ia4", pi_f_dir, progress=False)
    with pytest.raises(ConfigError, match="need the AT run's directory"):
        finetune.train(config("il"), student, tmp_path / "ia5", pi_f_dir, False, False, at)
    with pytest.raises(ConfigError, match=r"FinetuneConfig\.from_at.*only rule 'il'"):
        FinetuneConfig(rule="ce", from_at="start")
    with pytest.raises(ConfigError, match=r"FinetuneConfig\.from_at.*one of"):
        FinetuneConfig(rule="il", from_at="yes")
    with pytest.raises(ConfigError, match=r"FinetuneConfig\.from_at.*select_every > 0"):
        FinetuneConfig(rule="il", from_at="candidate")


def _student_pi_f_and_at(tmp_path: Path) -> tuple[Path, Path, Path, torch.Tensor]:
    """A student, its pi_f, AT's fine-tuning of it and that actor's first-layer weight (what
    tells AT's actor from IA's in a fake score)."""
    student = make_student(tmp_path / "student")
    pi_f_dir = make_pi_f(tmp_path / "imitate", student)
    at = finetune.train(config("ce"), student, tmp_path / "at", progress=False)
    return student, pi_f_dir, at, finetune.load(at, student, rule="ce")[0].mean.net[0].weight


@pytest.mark.parametrize("at_score, kept", [(10.0, True), (3.0, False), (-10.0, False)])
def test_at_as_a_candidate_is_kept_only_if_it_scores_best(
    at_score: float, kept: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    student, pi_f_dir, at, at_weight = _student_pi_f_and_at(tmp_path)

    def scores(*args: object, **kw: object):  # AT's actor scores at_score; the others 0, 1, ...
        calls = iter(range(100))
        return lambda actor: (
            at_score if torch.equal(actor.mean.net[0].weight, at_weight) else float(next(calls))
        )

    monkeypatch.setattr(finetune, "selection_score", scores)
    own = config("il", select_every=1, select_episodes=2)
    alone = finetune.train(own, student, tmp_path / "alone", pi_f_dir, progress=False)
    chosen = config("il", select_every=1, select_episodes=2, from_at="candidate")
    out = finetune.train(chosen, student, tmp_path / "ia", pi_f_dir, False, False, at)
    record = read_artifact(out)
    assert TINY.num_iterations == 3  # so IA's own best is its last iterate, scored 3: 3.0 ties
    assert record.info["at"] == {"score": at_score, "kept": kept}
    assert record.info["selected"] == {"step": 3, "score": 3.0}  # a trained iterate, not pi_s
    assert read_artifact(alone).info["selected"] == record.info["selected"]
    expected = at if kept else alone  # IA's own pick is the one its run alone makes
    assert record.files[WEIGHTS] == read_artifact(expected).files[WEIGHTS]
    # the training is the same run: AT as a candidate changes only which actor is kept
    rows = read_csv(out / "metrics.csv")["loss/policy"]
    assert rows == read_csv(tmp_path / "alone" / "metrics.csv")["loss/policy"]
    # picked after both fine-tunings (the pipeline's select_il), the same artifact, with IA's
    # own run in its upstream
    picked = read_artifact(
        finetune.select_il(chosen, student, pi_f_dir, alone, at, tmp_path / "picked")
    )
    assert (picked.files, picked.config, picked.info) == (record.files, record.config, record.info)
    assert (picked.env, picked.network) == (record.env, record.network)
    assert picked.upstream == record.upstream | {"finetune_il": read_artifact(alone).identity()}
    with pytest.raises(ConfigError, match="only 'candidate' selects"):
        finetune.select_il(own, student, pi_f_dir, alone, at, tmp_path / "no")
    other = chosen.replace(select_episodes=3)
    with pytest.raises(CheckpointError, match=r"from_at='no' \(select_episodes: 2 there, 3 here"):
        finetune.select_il(other, student, pi_f_dir, alone, at, tmp_path / "other")
    assert not (tmp_path / "no").exists() and not (tmp_path / "other").exists()


@pytest.mark.parametrize("at_rescored, kept", [(6.0, True), (4.0, False)])
def test_rescoring_keeps_the_best_candidate_on_its_own_episodes_and_judges_at_by_them(
    at_rescored: float, kept: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    student, pi_f_dir, at, at_weight = _student_pi_f_and_at(tmp_path)
    seen: list[torch.Tensor] = []  # IA's actors in the order select_every scored them

    def is_at(actor: GaussianActor) -> bool:
        return torch.equal(actor.mean.net[0].weight, at_weight)

    def scores(env_config, rule, episodes, seed, device="cpu"):
        if episodes == 2:  # select_every's: IA's start and iterates score 0, 1, 2, 3; AT 10

            def select(actor: GaussianActor) -> float:
                if is_at(actor):
                    return 10.0
                seen.append(actor.mean.net[0].weight.detach().clone())
                return float(len(seen) - 1)

            return select
        assert (episodes, seed) == (5, finetune.RESCORE_SEED + TINY.seed)
        again = {2: 5.0, 3: 1.0}  # the second score prefers iterate 2 to iterate 3

        def rescore(actor: GaussianActor) -> float:
            if is_at(actor):
                return at_rescored
            w = actor.mean.net[0].weight
            return again[next(i for i, x in enumerate(seen) if torch.equal(x, w))]

        return rescore

    monkeypatch.setattr(finetune, "selection_score", scores)
    kw = {"select_every": 1, "select_episodes": 2, "rescore_top": 2, "rescore_episodes": 5}
    own = config("il", **kw)
    alone = finetune.train(own, student, tmp_path / "alone", pi_f_dir, progress=False)
    chosen = config("il", from_at="candidate", **kw)
    seen.clear()  # the same training again: its iterates score as before
    out = finetune.train(chosen, student, tmp_path / "ia", pi_f_dir, False, False, at)
    record = read_artifact(out)
    candidates = [
        {"step": 3, "score": 3.0, "rescored": 1.0},
        {"step": 2, "score": 2.0, "rescored": 5.0},
    ]
    want = {"step": 2, "score": 2.0, "rescored": 5.0, "candidates": candidates}
    assert read_artifact(alone).info["selected"] == want
    assert record.info["selected"] == want
    # AT scores best on the selection's episodes, but is judged on the rescoring's
    assert record.info["at"] == {"score": 10.0, "rescored": at_rescored, "kept": kept}
    expected = at if kept else alone
    assert record.files[WEIGHTS] == read_artifact(expected).files[WEIGHTS]
    picked = read_artifact(
        finetune.select_il(chosen, student, pi_f_dir, alone, at, tmp_path / "picked")
    )
    assert (picked.files, picked.info) == (record.files, record.info)
    unscored = finetune.train(
        config("il", select_every=1, select_episodes=2),
        student,
        tmp_path / "plain",
        pi_f_dir,
        progress=False,
    )
    with pytest.raises(CheckpointError, match=r"rescore_top: 0 there, 2 here"):
        finetune.select_il(chosen, student, pi_f_dir, unscored, at, tmp_path / "other")


def test_rescoring_refuses_bad_configs() -> None:
    with pytest.raises(ConfigError, match=r"FinetuneConfig\.rescore_top.*select_every > 0"):
        FinetuneConfig(rescore_top=2)
    with pytest.raises(ConfigError, match=r"FinetuneConfig\.rescore_top.*>= 0"):
        FinetuneConfig(select_every=1, rescore_top=-1)
    with pytest.raises(ConfigError, match=r"FinetuneConfig\.rescore_episodes"):
        FinetuneConfig(select_every=1, rescore_top=1, rescore_episodes=0)


def test_pick_keeps_the_best_candidate_on_its_own_episodes_under_its_rule(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    student, pi_f_dir, at, _ = _student_pi_f_and_at(tmp_path)
    longer = finetune.train(
        config("ce").replace(mappo=TINY.replace(total_env_steps=80)),
        student,
        tmp_path / "at2",
        progress=False,
    )
    ia = finetune.train(config("il"), student, tmp_path / "ia", pi_f_dir, progress=False)
    runs = {"finetune_il": ia, "finetune_ce": at, "finetune_ce2": longer}
    first = {name: finetune.load(d)[0].mean.net[0].weight for name, d in runs.items()}
    scored: dict[str, float] = {}
    asked: list[tuple[object, int, int]] = []

    def scores(env_config, rule, episodes, seed, device="cpu"):
        asked.append((type(rule), episodes, seed))

        def score(actor: GaussianActor) -> float:
            w = actor.mean.net[0].weight
            return scored[next(n for n, x in first.items() if torch.equal(x, w))]

        return score

    monkeypatch.setattr(finetune, "selection_score", scores)
    pick = finetune.PickConfig(rule="il", episodes=7, seed=3)
    for want, values in (("finetune_ce2", (1.0, 2.0, 5.0)), ("finetune_il", (4.0, 4.0, 1.0))):
        scored.update(zip(runs, values, strict=True))  # a tie keeps the first named
        out = finetune.pick(pick, student, runs, tmp_path / want, pi_f_dir)
        record = read_artifact(out)
        assert record.files[WEIGHTS] == read_artifact(runs[want]).files[WEIGHTS]
        assert record.info == {"picked": want, "scores": dict(zip(runs, values, strict=True))}
        assert record.config == pick.to_dict() and record.stage == "finetune"
        assert record.network == read_artifact(runs[want]).network
        named = {name: read_artifact(d).identity() for name, d in runs.items()}
        assert record.upstream == {
            "distill": read_artifact(student).identity(),
            "imitate": read_artifact(pi_f_dir).identity(),
            **named,
        }
        # it loads as a fine-tuning of rule il, under the pi_f and from the pi_s it names
        finetune.load(out, student, pi_f_dir, rule="il")
    assert asked == [(LearnedRule, 7, finetune.RESCORE_SEED + 3)] * 2
    # under the central rule: AT's runs only, no pi_f
    scored.update({"finetune_ce": 2.0, "finetune_ce2": 1.0})
    at_runs = {"finetune_ce": at, "finetune_ce2": longer}
    ce_pick = finetune.PickConfig(rule="ce", episodes=7, seed=3)
    record = read_artifact(finetune.pick(ce_pick, student, at_runs, tmp_path / "ce"))
    assert record.info["picked"] == "finetune_ce" and "imitate" not in record.upstream
    assert asked[-1] == (CentralRule, 7, finetune.RESCORE_SEED + 3)
    with pytest.raises(ConfigError, match="at least one candidate"):
        finetune.pick(ce_pick, student, {}, tmp_path / "none")
    with pytest.raises(ConfigError, match="imitate_dir"):
        finetune.pick(pick, student, at_runs, tmp_path / "no_pi_f")
    other = make_student(tmp_path / "other_student", seed=1)
    with pytest.raises(CheckpointError, match="distill run"):
        finetune.pick(ce_pick, other, at_runs, tmp_path / "other")
    # IA's run is checked against the pi_f it is scored under
    other_pi_f = make_pi_f(tmp_path / "other_imitate", student, seed=1)
    with pytest.raises(CheckpointError, match="imitate run"):
        finetune.pick(pick, student, runs, tmp_path / "other_pi_f", other_pi_f)
    for bad, field in (
        ({"rule": "lf"}, "rule"),
        ({"episodes": 0}, "episodes"),
        ({"seed": -1}, "seed"),
    ):
        with pytest.raises(ConfigError, match=rf"PickConfig\.{field}"):
            finetune.PickConfig(**bad)
    assert not any((tmp_path / d).exists() for d in ("none", "no_pi_f", "other", "other_pi_f"))


def test_the_six_methods_compose_the_right_parts(tmp_path: Path) -> None:
    student = make_student(tmp_path / "student")
    pi_f_dir = make_pi_f(tmp_path / "imitate", student)
    at_ce = finetune.train(config("ce"), student, tmp_path / "at", progress=False)
    at_il = finetune.train(config("il"), student, tmp_path / "ia", pi_f_dir, progress=False)
    artifacts = Artifacts(distill=student, imitate=pi_f_dir, finetune_ce=at_ce, finetune_il=at_il)
    kinds = {
        "RAN": RandomRule,
        "CE": CentralRule,
        "AT": CentralRule,
        "LF": LeaderFollowerRule,
        "IL": LearnedRule,
        "IA": LearnedRule,
        "Scripted-CE": CentralRule,
        "Scripted-IL": LearnedRule,
        "Local": LocalRule,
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
    torch.testing.assert_close(actions["CE"], actions["Local"])
    assert not torch.allclose(actions["CE"], actions["AT"])
    assert not torch.allclose(actions["AT"], actions["IA"])
    swapped = dataclasses.replace(artifacts, finetune_ce=at_il, finetune_il=at_ce)
    with pytest.raises(CheckpointError, match="fine-tuned under rule 'il', not 'ce'"):
        build("AT", swapped)
    assert method("ia-mappo").name == "IA"
    with pytest.raises(ValueError, match="expected one of"):
        method("XX")
    with pytest.raises(ValueError, match="needs the finetune_il artifact"):
        build("IA", dataclasses.replace(artifacts, finetune_il=None))
