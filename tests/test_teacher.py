"""The teacher stage: artifact round trip, evaluation, CLI, config errors."""

import json
from pathlib import Path

import pytest
import torch

from iamappo.cli import main
from iamappo.common.artifact import RECORD, WEIGHTS, read_artifact
from iamappo.common.config import load_config
from iamappo.common.errors import CheckpointError, ConfigError
from iamappo.common.lock import LOCK
from iamappo.common.runlog import read_csv
from iamappo.env import FMAConfig, FMAEnv
from iamappo.hierarchy.rollout import SELECT_SEED, selection_score
from iamappo.hierarchy.rules import fixed_rule, make_rule
from iamappo.mappo import MAPPOConfig
from iamappo.stages import teacher
from iamappo.stages.teacher import POOL_EPISODES, TeacherConfig, training_starts

TINY = TeacherConfig(
    formation=4,
    env=FMAConfig(episode_length=8),
    mappo=MAPPOConfig(
        num_envs=4,
        rollout_steps=8,
        total_env_steps=64,
        update_epochs=1,
        num_minibatches=2,
        hidden_sizes=(8,),
    ),
)


@pytest.mark.parametrize("inputs", ["raw", "relative"])
def test_teacher_artifact_round_trips_and_evaluates(inputs: str, tmp_path: Path) -> None:
    config = TINY.replace(mappo={"inputs": inputs})
    out = teacher.train(config, tmp_path / "f4", progress=False)
    actor, record = teacher.load(out)
    assert record.stage == "teacher" and record.kind == "actor" and record.upstream == {}
    assert record.config["formation"] == 4 and record.env == TINY.env.to_dict()
    assert TeacherConfig.from_dict(record.config) == config
    want = {"obs_dim": 34, "act_dim": 2, "hidden_sizes": [8], "inputs": inputs, "id_dim": 0}
    assert record.network == actor.spec() == want
    results = teacher.evaluate(out, episodes=5, seed=0)
    assert set(results) == {"teacher", "scripted", "random"}
    for summary in results.values():
        assert summary["episodes"] == 5 and 0.0 <= summary["formation_ok"] <= 1.0
    # the same seeds for every policy: the scripted controller beats random actions here too
    assert results["scripted"]["R"] > results["random"]["R"]
    assert torch.isfinite(actor.log_std).all()
    assert sorted(p.name for p in out.iterdir()) == [
        LOCK,  # the run directory's lock (common.lock)
        RECORD,
        "checkpoints",
        "metrics.csv",
        "tensorboard",
        WEIGHTS,
    ]


def test_a_damaged_policy_is_refused(tmp_path: Path) -> None:
    out = teacher.train(TINY, tmp_path / "f4", progress=False)
    weights = (out / WEIGHTS).read_bytes()
    (out / WEIGHTS).write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="run the stage again"):
        teacher.load(out)
    (out / WEIGHTS).write_bytes(weights)
    record = json.loads((out / RECORD).read_text())
    record["config"]["mappo"]["hidden_sizes"] = [16]
    (out / RECORD).write_text(json.dumps(record))
    with pytest.raises(CheckpointError, match="contradicts itself"):
        teacher.load(out)


def test_formation_must_be_one_of_the_envs() -> None:
    with pytest.raises(ConfigError, match=r"TeacherConfig\.formation=3"):
        TeacherConfig(formation=3)


def test_overrides_go_to_their_section() -> None:
    overrides = ["formation=4", "env.episode_length=50", "mappo.num_envs=8"]
    config = load_config(TeacherConfig, None, overrides)
    assert config.env.episode_length == 50 and config.mappo.num_envs == 8
    assert config.formation == 4
    # a bare key that names one field of one section goes to that section
    assert load_config(TeacherConfig, None, ["episode_length=50"]).env.episode_length == 50
    with pytest.raises(ConfigError, match="num_env"):
        load_config(TeacherConfig, None, ["mappo.num_env=8"])


def test_cli_trains_resumes_and_evaluates(tmp_path: Path, capsys) -> None:
    args = [
        "teacher",
        "--formation",
        "8",
        "--out",
        str(tmp_path / "f8"),
        "env.episode_length=8",
        "mappo.num_envs=4",
        "mappo.rollout_steps=8",
        "mappo.total_env_steps=64",
        "mappo.num_minibatches=2",
        "mappo.update_epochs=1",
    ]
    assert main(args) == 0
    assert main(args) == 1  # the directory holds a run: refused without --resume
    assert "already holds a run" in capsys.readouterr().err
    assert main([*args, "--resume"]) == 0  # nothing left to do, still writes the policy
    run = ["evaluate-teacher", "--run", str(tmp_path / "f8"), "--episodes", "3"]
    assert main(run) == 0
    table = capsys.readouterr().out
    assert "teacher" in table and "scripted" in table and "random" in table
    assert main(["evaluate-teacher", "--run", str(tmp_path / "missing")]) == 2


def test_a_teacher_can_optimise_one_reward_term_alone(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"TeacherConfig\.reward='R_x'"):
        TeacherConfig(reward="R_x")
    config = TeacherConfig.from_dict({**TINY.to_dict(), "reward": "R_e"})
    out = teacher.train(config, tmp_path / "r_e", progress=False)
    _, record = teacher.load(out)
    assert record.config["reward"] == "R_e"


@pytest.mark.slow
def test_an_f4_teacher_beats_random_actions(tmp_path: Path) -> None:
    # ~2.5 min on 2 cores; shorter runs pass through a phase where the swarm flees out of the area
    config = TeacherConfig(formation=4, mappo=MAPPOConfig(total_env_steps=1_000_000))
    out = teacher.train(config, tmp_path / "f4", progress=False)
    results = teacher.evaluate(out, episodes=100, seed=7)
    teacher_row, rand = results["teacher"], results["random"]
    assert teacher_row["R"] > 0.7 * rand["R"]  # at least 30 % less penalty
    assert teacher_row["collisions"] < 0.5 * rand["collisions"]


def _central_f8() -> TeacherConfig:
    return TINY.replace(formation=8, division="central")


def test_a_central_teacher_learns_its_part_beside_its_partner(tmp_path: Path) -> None:
    f4 = teacher.train(TINY, tmp_path / "teacher4", progress=False)
    config = _central_f8()
    out = teacher.train(config, tmp_path / "teacher8", progress=False, partners=[f4])
    _, record = teacher.load(out)
    assert record.upstream == {"teacher4": teacher.load(f4)[1].identity()}
    assert TeacherConfig.from_dict(record.config).division == "central"
    # the partner: F4 agents act as the F4 teacher does; the learner's steps are F8's only
    partner, ids = teacher._partner(config, {4: f4})
    assert ids == record.upstream
    env = FMAEnv(config.env, num_envs=3, seed=9)
    pattern = torch.tensor([[8] * 4 + [4] * 4, [4] * 8, [8] * 8])
    action, acts = partner(env.observe_team(pattern)[0], pattern)
    assert torch.equal(acts, pattern == 8)
    f4_actor = teacher.load(f4)[0]
    with torch.no_grad():
        want = f4_actor(env.observe_team(pattern)[0])
    torch.testing.assert_close(action[pattern == 4], want[pattern == 4])


def test_selection_keeps_the_best_scored_iterate_of_a_central_teacher(tmp_path: Path) -> None:
    f4 = teacher.train(TINY, tmp_path / "teacher4", progress=False)
    config = _central_f8()
    last = teacher.train(config, tmp_path / "last", progress=False, partners=[f4])
    chosen = config.replace(select_every=1, select_episodes=3)
    out = teacher.train(chosen, tmp_path / "chosen", progress=False, partners=[f4])
    partners = {4: teacher.load(f4)[0]}
    seed = SELECT_SEED + TINY.mappo.seed
    score = selection_score(config.env, make_rule("ce"), 3, seed, partners=partners, formation=8)
    actor = teacher.load(out)[0]
    state = torch.get_rng_state()
    first = score(actor)
    assert score(actor) == first  # the same episodes
    assert torch.equal(torch.get_rng_state(), state)  # and no draw on torch's own RNG
    rows = read_csv(tmp_path / "chosen" / "metrics.csv")
    assert len(rows["select/R"]) == TINY.mappo.num_iterations  # a score after every iteration
    selected = read_artifact(out).info["selected"]
    assert first == selected["score"] >= max(rows["select/R"])
    # the training is the same run: its last iterate is the unselected artifact
    assert rows["loss/policy"] == read_csv(tmp_path / "last" / "metrics.csv")["loss/policy"]
    assert score(teacher.load(last)[0]) == rows["select/R"][-1]
    # the partner plays the F4 agent-steps: with the actor as its own partner, the score is
    # that of the actor playing every agent-step
    alone = selection_score(config.env, make_rule("ce"), 3, seed)(actor)
    own = selection_score(config.env, make_rule("ce"), 3, seed, partners={4: actor}, formation=8)
    assert own(actor) == alone != first
    with pytest.raises(ValueError, match="pass the actor's formation"):
        selection_score(config.env, make_rule("ce"), 3, seed, partners=partners)


def test_a_fixed_teacher_is_scored_in_its_own_formation(tmp_path: Path) -> None:
    out = teacher.train(
        TINY.replace(select_every=1, select_episodes=3), tmp_path / "t4", progress=False
    )
    rows = read_csv(tmp_path / "t4" / "metrics.csv")
    score = selection_score(TINY.env, fixed_rule(4), 3, SELECT_SEED + TINY.mappo.seed)
    assert score(teacher.load(out)[0]) == read_artifact(out).info["selected"]["score"]
    assert read_artifact(out).info["selected"]["score"] >= max(rows["select/R"])
    for field, value in (("select_every", -1), ("select_episodes", 0)):
        with pytest.raises(ConfigError, match=rf"TeacherConfig\.{field}={value}"):
            TINY.replace(**{field: value})
    # a record written before the option existed loads as what it was: no selection
    old = {k: v for k, v in TINY.to_dict().items() if not k.startswith("select")}
    assert TeacherConfig.from_dict(old).select_every == 0


def test_partners_are_checked_before_any_training(tmp_path: Path) -> None:
    f4 = teacher.train(TINY, tmp_path / "teacher4", progress=False)
    with pytest.raises(ConfigError, match=r"needs a partner teacher for each formation \[4\]"):
        teacher.train(_central_f8(), tmp_path / "a", progress=False)
    with pytest.raises(ConfigError, match="division='fixed' pins every agent"):
        teacher.train(TINY.replace(formation=8), tmp_path / "b", progress=False, partners=[f4])
    with pytest.raises(CheckpointError, match="two teachers of F4"):
        teacher.train(_central_f8(), tmp_path / "c", progress=False, partners=[f4, f4])
    f8 = teacher.train(TINY.replace(formation=8), tmp_path / "teacher8", progress=False)
    with pytest.raises(CheckpointError, match="is a teacher of F8, given as the teacher of F4"):
        teacher.train(_central_f8(), tmp_path / "d", progress=False, partners={4: f8})
    other_env = teacher.train(
        TINY.replace(env={"episode_length": 9}), tmp_path / "t4b", progress=False
    )
    with pytest.raises(ConfigError, match="trained on another env"):
        teacher.train(_central_f8(), tmp_path / "e", progress=False, partners=[other_env])
    with pytest.raises(ConfigError, match=r"TeacherConfig\.division='mixed'"):
        TeacherConfig(division="mixed")
    assert not any((tmp_path / d).exists() and any((tmp_path / d).iterdir()) for d in "abcde")


def test_a_teacher_trains_from_the_scripted_pool(tmp_path: Path) -> None:
    assert training_starts(TINY) is None  # the paper's: the task's own initial states
    config = TINY.replace(starts="scripted", start_share=0.25)
    pool = training_starts(config)
    assert pool is not None and len(pool) == POOL_EPISODES * 8 and pool.share == 0.25
    # seeded from the teacher's seed: another seed records other episodes
    other = training_starts(config.replace(mappo={"seed": 1}))
    assert other is not None and not torch.equal(pool.states["p"], other.states["p"])
    out = teacher.train(config, tmp_path / "f4", progress=False)
    _, record = teacher.load(out)
    assert TeacherConfig.from_dict(record.config) == config


def test_bad_start_options_name_the_field() -> None:
    with pytest.raises(ConfigError, match=r"TeacherConfig\.starts='demo'"):
        TeacherConfig(starts="demo")
    with pytest.raises(ConfigError, match=r"TeacherConfig\.start_share=2"):
        TeacherConfig(start_share=2.0)
    # a record written before the option existed loads as what it was
    old = {k: v for k, v in TINY.to_dict().items() if k not in ("starts", "start_share")}
    assert TeacherConfig.from_dict(old).starts == "task"
