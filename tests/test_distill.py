"""Policy distillation: the replay memory, the student's fit, refusals, resume, evaluation."""

import collections
import json
import math
from pathlib import Path

import pytest
import torch

import iamappo.stages.distill as distill
from iamappo.common.artifact import RECORD, WEIGHTS, read_artifact, state_bytes, write_artifact
from iamappo.common.checkpoint import latest_checkpoint
from iamappo.common.errors import CheckpointError, ConfigError, ConfigMismatchError, TrainingError
from iamappo.common.networks import GaussianActor
from iamappo.common.runlog import read_csv
from iamappo.env import FMAConfig, FMAEnv
from iamappo.hierarchy.rollout import actor_policy
from iamappo.hierarchy.rules import make_rule
from iamappo.mappo import MAPPOConfig
from iamappo.stages.distill import (
    DistillConfig,
    ReplayMemory,
    distillation_loss,
    fill_replay,
    load_teachers,
)
from iamappo.stages.teacher import TeacherConfig

# short episodes, many of them (what the student generalises from is the variety of initial
# states), and a pursuer that starts close, so that R < 0 within the episode
ENV = FMAConfig(episode_length=5, adversary_init_distance=(0.5, 1.5))
F8_ONLY = ENV.replace(
    formations=(8,),
    teams=((tuple(range(8)),),),
    max_speeds=(0.5,),
    division_intervals=((0.0, math.inf),),
    template_radii=(1.0,),
)
TINY = DistillConfig(
    episodes_per_teacher=32,
    holdout_episodes=8,
    num_envs=32,
    capacity=10_000,
    epochs=6,
    batch_size=128,
    lr=1e-2,
    checkpoint_every=1,
)


pytestmark = pytest.mark.usefixtures("one_thread")


def make_teacher(out: Path, formation: int, env: FMAConfig = ENV, seed: int = 0) -> Path:
    """A teacher artifact: a random MLP whose mean actions span most of [-1, 1]."""
    torch.manual_seed(seed)
    actor = GaussianActor(env.team_obs_dim, 2, (16,), init_log_std=-0.5)
    with torch.no_grad():
        actor.mean.net[-1].weight.mul_(40)
    config = TeacherConfig(formation=formation, env=env, mappo=MAPPOConfig(hidden_sizes=(16,)))
    out.mkdir(parents=True)
    write_artifact(
        out,
        stage="teacher",
        kind="actor",
        files={WEIGHTS: state_bytes(actor)},
        config=config.to_dict(),
        upstream={},
        env=env.to_dict(),
        network=actor.spec(),
    )
    return out


@pytest.fixture
def teachers(tmp_path: Path) -> dict[int, Path]:
    return {c: make_teacher(tmp_path / f"teacher{c}", c, seed=c) for c in (8, 4)}


# ---- config ----
def test_config_errors_name_the_field() -> None:
    bad = [("capacity", 0), ("lr", 0.0), ("batch_size", 0), ("hidden_sizes", [])]
    bad += [("dagger_rounds", -1), ("dagger_rounds", 50), ("dagger_episodes", 0)]
    bad += [("collect", "hierarchy")]
    for field, value in bad:
        with pytest.raises(ConfigError, match=rf"DistillConfig\.{field}="):
            DistillConfig(**{field: value})
    with pytest.raises(ConfigError, match="unknown DistillConfig field"):
        DistillConfig.from_dict({"epoch": 3})
    config = DistillConfig(hidden_sizes=[32, 32])
    assert config.hidden_sizes == (32, 32)
    assert DistillConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config


# ---- replay memory ----
def test_replay_memory_keeps_exactly_the_last_lambda_pairs() -> None:
    gen = torch.Generator().manual_seed(0)
    memory = ReplayMemory(capacity=37, obs_dim=3, act_dim=2)
    oracle: collections.deque = collections.deque(maxlen=37)
    counter = 0
    for m in [1, 5, 20, 0, 13, 37, 2, 50, 36, 1, 80, 3]:  # fills, wraps, and overflows at once
        obs = torch.arange(counter, counter + m, dtype=torch.float32)[:, None].expand(m, 3)
        action = torch.randn(m, 2, generator=gen)
        memory.add(obs, action)
        oracle.extend(zip(obs, action, strict=True))
        counter += m
        got_obs, got_action = memory.contents()
        assert len(memory) == len(oracle) == got_obs.shape[0]
        assert torch.equal(got_obs, torch.stack([o for o, _ in oracle]))
        assert torch.equal(got_action, torch.stack([a for _, a in oracle]))
    assert memory.obs.shape[0] == 37  # never more storage than Lambda


def test_fill_replay_stores_each_teachers_mean_action_on_its_own_observations(
    teachers: dict[int, Path],
) -> None:
    loaded = load_teachers(list(teachers.values()))
    assert list(loaded.actors) == [8, 4]  # env.formations order, whatever order given
    memories = fill_replay(loaded, episodes=6, capacity=10_000, num_envs=4, seed=3)
    for c, memory in memories.items():
        assert len(memory) == 6 * ENV.episode_length * ENV.num_agents  # 2 batches, last cut to 2
        obs, action = memory.contents()
        with torch.no_grad():
            assert torch.equal(action, loaded.actors[c](obs))
        # the first pairs: teacher c's h'_i on the seeded initial state, its slots laid out for c
        env = FMAEnv(ENV, num_envs=4, seed=3)
        first = env.observe_team(torch.full_like(env.state.pattern, c))[0].flatten(0, 1)
        assert torch.equal(obs[: first.shape[0]], first)
    # F4's h'_i has 3 teammates and zeros in the other 4 slots (the padding to max(C) - 1)
    assert bool((memories[4].contents()[0][:, 6 + 4 * 3 :] == 0).all())
    assert capped_is_newest(loaded)


def test_noisy_collection_visits_other_states_and_still_labels_with_the_mean(
    teachers: dict[int, Path],
) -> None:
    loaded = load_teachers(list(teachers.values()))
    plain = fill_replay(loaded, episodes=2, capacity=10_000, num_envs=2, seed=3, noise=0.0)
    noisy = fill_replay(loaded, episodes=2, capacity=10_000, num_envs=2, seed=3, noise=1.0)
    again = fill_replay(loaded, episodes=2, capacity=10_000, num_envs=2, seed=3, noise=1.0)
    for c, memory in noisy.items():
        obs, action = memory.contents()
        with torch.no_grad():
            assert torch.equal(action, loaded.actors[c](obs))  # labels: the teacher's mean
        per_step = 2 * ENV.num_agents
        plain_obs = plain[c].contents()[0]
        assert torch.equal(obs[:per_step], plain_obs[:per_step])  # same initial states
        assert not torch.equal(obs[per_step:], plain_obs[per_step:])  # then the noise acts
        assert torch.equal(obs, again[c].contents()[0])  # seeded


def test_central_collection_keeps_each_agent_step_for_the_teacher_of_its_pattern(
    tmp_path: Path,
) -> None:
    # the pursuer starts on either side of the rule's 2.8 m threshold: F8 and F4 steps both occur
    env_config = ENV.replace(adversary_init_distance=(2.0, 3.6))
    dirs = [make_teacher(tmp_path / f"t{c}", c, env=env_config, seed=c) for c in (8, 4)]
    loaded = load_teachers(dirs)
    memories = fill_replay(loaded, 3, 10_000, num_envs=4, seed=3, noise=0.0, collect="central")
    # the oracle: the hierarchy played by hand, 2 teachers x 3 episodes = 6 envs in 2 batches
    expected: dict[int, list[torch.Tensor]] = {8: [], 4: []}
    rule = make_rule("ce")
    env = FMAEnv(env_config, num_envs=4, seed=3)
    for kept, seed in ((4, 3), (2, None)):  # the second batch runs on from the first's generator
        env.reset(seed=seed)
        for _ in range(env_config.episode_length):
            pattern = rule(env)
            h = env.observe_team(pattern)[0]
            action = torch.zeros(*h.shape[:-1], 2)
            with torch.no_grad():
                for c, actor in loaded.actors.items():
                    action = torch.where((pattern == c).unsqueeze(-1), actor(h), action)
            for c in expected:
                expected[c].append(h[:kept][pattern[:kept] == c])
            env.step(action, pattern)
    counts = {c: len(m) for c, m in memories.items()}
    assert min(counts.values()) > 0  # both patterns were played
    assert sum(counts.values()) == 6 * env_config.episode_length * env_config.num_agents
    for c, memory in memories.items():
        obs, action = memory.contents()
        assert torch.equal(obs, torch.cat(expected[c]))
        with torch.no_grad():
            assert torch.equal(action, loaded.actors[c](obs))  # labelled by its own teacher


def test_both_collections_hold_the_fixed_half_then_the_central_half(tmp_path: Path) -> None:
    env_config = ENV.replace(adversary_init_distance=(2.0, 3.6))  # the rule plays F8 and F4
    dirs = [make_teacher(tmp_path / f"t{c}", c, env=env_config, seed=c) for c in (8, 4)]
    loaded = load_teachers(dirs)

    def fill(collect: str, episodes: int) -> dict[int, distill.ReplayMemory]:
        return fill_replay(loaded, episodes, 10_000, num_envs=2, seed=3, collect=collect)

    both, fixed, central = fill("both", 5), fill("fixed", 3), fill("central", 2)
    for c, memory in both.items():
        parts = zip(fixed[c].contents(), central[c].contents(), strict=True)
        expected = [torch.cat(part) for part in parts]
        assert all(
            torch.equal(got, want) for got, want in zip(memory.contents(), expected, strict=True)
        )
    steps = env_config.episode_length * env_config.num_agents
    assert all(len(both[c]) == 3 * steps + len(central[c]) for c in both)  # ceil(5 / 2) fixed
    assert sum(len(m) for m in central.values()) == 2 * 2 * steps  # floor(5 / 2) per teacher
    assert min(len(m) for m in central.values()) > 0  # the central half played both patterns


@pytest.mark.parametrize("field", ["episodes_per_teacher", "holdout_episodes"])
def test_both_collections_need_two_episodes_to_halve(field: str) -> None:
    with pytest.raises(ConfigError, match=f"{field}.*collect='both'"):
        DistillConfig(collect="both", **{field: 1})
    DistillConfig(collect="fixed", **{field: 1})  # one episode is enough for one collection


def test_a_central_collection_that_never_plays_a_pattern_is_refused(
    teachers: dict[int, Path], tmp_path: Path
) -> None:
    # the pursuer starts within 1.5 m, under the rule's 2.8 m: every agent holds F4 throughout
    config = TINY.replace(episodes_per_teacher=2, holdout_episodes=1, epochs=1, collect="central")
    with pytest.raises(ConfigError, match=r"collect='central'.*F\[8\]"):
        distill.train(config, teachers, tmp_path / "distill", progress=False)


def capped_is_newest(loaded: distill.Teachers) -> bool:
    full = fill_replay(loaded, episodes=3, capacity=10_000, num_envs=4, seed=1)[8].contents()[0]
    capped = fill_replay(loaded, episodes=3, capacity=100, num_envs=4, seed=1)[8].contents()[0]
    return torch.equal(capped, full[-100:])


# ---- the student ----
def test_the_student_reproduces_a_teacher_it_can_represent(tmp_path: Path) -> None:
    teacher_dir = make_teacher(tmp_path / "teacher8", 8, env=F8_ONLY)
    config = TINY.replace(
        episodes_per_teacher=128, num_envs=128, epochs=30, batch_size=256, hidden_sizes=[64]
    )
    out = distill.train(config, {8: teacher_dir}, tmp_path / "student", progress=False)
    rows = read_csv(out / "metrics.csv")
    assert rows["step"] == [float(i) for i in range(1, 31)]
    assert rows["loss/distill"][-1] < 0.05 * rows["loss/distill"][0]  # the loss decreases
    student, record = distill.load(out, {8: teacher_dir})
    teacher = load_teachers({8: teacher_dir}).actors[8]
    # held-out states: teacher play from another seed than the training episodes
    obs, action = fill_replay(load_teachers([teacher_dir]), 64, 10_000, 64, seed=99)[8].contents()
    with torch.no_grad():
        mse = float(distillation_loss(student(obs), action))
        assert mse < 0.03 * float(action.var())  # 97 % of the teacher's variation explained
        assert record.info["holdout/mse"] < 0.03 * float(action.var())
        # it plugs into the policy interface as the teachers do
        env = FMAEnv(F8_ONLY, num_envs=2, seed=5)
        pattern = torch.full_like(env.state.pattern, 8)
        close = actor_policy(student)(env, pattern) - actor_policy(teacher)(env, pattern)
        assert float(close.abs().max()) < 0.2


def test_two_teachers_distil_into_one_student(teachers: dict[int, Path], tmp_path: Path) -> None:
    out = distill.train(TINY.replace(epochs=20), teachers, tmp_path / "student", progress=False)
    rows = read_csv(out / "metrics.csv")
    assert rows["loss/distill"][-1] < 0.2 * rows["loss/distill"][0]
    for column in ("holdout/mse", "holdout/mse_F8", "holdout/mse_F4"):  # it generalises
        assert rows[column][-1] < 0.75 * rows[column][0], column
    student, record = distill.load(out, teachers)
    assert record.stage == "distill" and record.kind == "actor"
    assert record.upstream == {
        f"teacher{c}": read_artifact(d).identity() for c, d in teachers.items()
    }
    assert record.config == TINY.replace(epochs=20).to_dict()
    assert student.log_std.shape == (2,)
    assert (tmp_path / "student" / "tensorboard").is_dir()


def test_the_target_is_the_clipped_teacher_action() -> None:
    student = torch.tensor([[1.0, -0.5], [0.2, 0.0]])
    teacher = torch.tensor([[3.0, -0.5], [0.2, -7.0]])
    assert float(distillation_loss(student, teacher)) == pytest.approx(1.0 / 4)


# ---- refusals ----
def test_teachers_that_do_not_make_one_set_are_refused(
    teachers: dict[int, Path], tmp_path: Path
) -> None:
    with pytest.raises(CheckpointError, match=r"no teacher for formation\(s\) \[4\]"):
        load_teachers({8: teachers[8]})
    with pytest.raises(CheckpointError, match="two teachers of F8"):
        load_teachers([teachers[8], make_teacher(tmp_path / "another8", 8), teachers[4]])
    with pytest.raises(CheckpointError, match="is a teacher of F8, given as the teacher of F4"):
        load_teachers({4: teachers[8], 8: teachers[4]})
    other_env = make_teacher(tmp_path / "t4_long", 4, env=ENV.replace(episode_length=20))
    with pytest.raises(CheckpointError, match=r"different env configs.*\['episode_length'\]"):
        load_teachers({8: teachers[8], 4: other_env})
    student = distill.train(TINY.replace(epochs=1), teachers, tmp_path / "s", progress=False)
    with pytest.raises(
        CheckpointError, match="holds a 'distill' artifact, not one of stage teacher"
    ):
        load_teachers({8: teachers[8], 4: student})


def test_a_student_refuses_teachers_it_was_not_distilled_from(
    teachers: dict[int, Path], tmp_path: Path
) -> None:
    out = distill.train(TINY.replace(epochs=1), teachers, tmp_path / "student", progress=False)
    distill.load(out)  # without teachers: nothing to compare
    impostor = make_teacher(tmp_path / "impostor4", 4, seed=123)
    with pytest.raises(CheckpointError, match=r"teacher F4 given is not the one recorded"):
        distill.load(out, {8: teachers[8], 4: impostor})
    with pytest.raises(CheckpointError, match="not one of stage distill"):
        distill.load(teachers[8])


def test_an_existing_run_is_not_overwritten_without_resume(
    teachers: dict[int, Path], tmp_path: Path
) -> None:
    out = distill.train(TINY.replace(epochs=2), teachers, tmp_path / "student", progress=False)
    weights = (out / WEIGHTS).read_bytes()
    with pytest.raises(TrainingError, match="already holds a run"):
        distill.train(TINY.replace(epochs=2), teachers, out, progress=False)
    distill.train(TINY.replace(epochs=2), teachers, out, resume=True, progress=False)
    assert (out / WEIGHTS).read_bytes() == weights  # nothing left to do: the same artifact
    with pytest.raises(CheckpointError, match=r"config\.lr"):
        distill.train(TINY.replace(epochs=2, lr=1e-3), teachers, out, resume=True, progress=False)


def test_a_resume_on_other_data_is_refused(
    teachers: dict[int, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    config = TINY.replace(epochs=2, checkpoint_every=1)
    out = tmp_path / "student"
    epoch = distill._epoch

    def die_in_the_second_epoch(*args, **kwargs):
        if latest_checkpoint(out) is not None:
            raise KeyboardInterrupt
        return epoch(*args, **kwargs)

    monkeypatch.setattr(distill, "_epoch", die_in_the_second_epoch)
    with pytest.raises(KeyboardInterrupt):
        distill.train(config, teachers, out, progress=False)
    monkeypatch.setattr(distill, "_epoch", epoch)
    real_fill = distill.fill_replay

    def other_data(*args, **kwargs):  # the same configuration and teachers, other pairs
        memories = real_fill(*args, **kwargs)
        for memory in memories.values():
            memory.obs += 1e-3
        return memories

    monkeypatch.setattr(distill, "fill_replay", other_data)
    with pytest.raises(ConfigMismatchError, match="replay_sha256"):
        distill.train(config, teachers, out, resume=True, progress=False)


def test_dagger_labels_the_students_own_states_with_the_teacher_of_each_pattern(
    teachers: dict[int, Path],
) -> None:
    loaded = load_teachers(list(teachers.values()))
    torch.manual_seed(0)
    student = GaussianActor(ENV.team_obs_dim, 2, (16,), init_log_std=0.0)
    obs, action = distill.student_states(loaded, student, episodes=3, num_envs=2, seed=5)
    block = 3 * ENV.episode_length * ENV.num_agents  # per rule: F8, F4, then the central rule
    assert obs.shape == (3 * block, ENV.team_obs_dim) and action.shape == (3 * block, 2)
    with torch.no_grad():
        by8, by4 = loaded.actors[8](obs), loaded.actors[4](obs)
        assert torch.equal(action[:block], by8[:block])
        assert torch.equal(action[block : 2 * block], by4[block : 2 * block])
        central = action[2 * block :]
        from8 = (central == by8[2 * block :]).all(-1)
        assert bool((from8 | (central == by4[2 * block :]).all(-1)).all())
    # the states are the student's: its first step is the seeded start, then its own actions
    env = FMAEnv(ENV, num_envs=2, seed=5)
    pattern = torch.full_like(env.state.pattern, 8)
    h = env.observe_team(pattern)[0]
    assert torch.equal(obs[: 2 * ENV.num_agents], h.flatten(0, 1))
    with torch.no_grad():
        env.step(student(h), pattern)
    second = env.observe_team(pattern)[0].flatten(0, 1)
    assert torch.equal(obs[2 * ENV.num_agents : 4 * ENV.num_agents], second)


@pytest.mark.parametrize("rounds", [0, 2])
def test_resume_after_an_interruption_equals_an_uninterrupted_run(
    rounds: int, teachers: dict[int, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # with DAgger, rounds start at epochs 2 and 4: the kill comes after the second
    config = TINY.replace(epochs=7, checkpoint_every=2, dagger_rounds=rounds, dagger_episodes=4)
    whole = distill.train(config, teachers, tmp_path / "whole", progress=False)

    epoch = distill._epoch
    calls = {"n": 0}

    def die_in_the_sixth_epoch(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt  # killed after epoch 5, logged but not checkpointed
        return epoch(*args, **kwargs)

    monkeypatch.setattr(distill, "_epoch", die_in_the_sixth_epoch)
    with pytest.raises(KeyboardInterrupt):
        distill.train(config, teachers, tmp_path / "killed", progress=False)
    assert latest_checkpoint(tmp_path / "killed").name == "step_000000000004"
    assert read_csv(tmp_path / "killed" / "metrics.csv")["step"] == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert not (tmp_path / "killed" / WEIGHTS).exists()
    monkeypatch.setattr(distill, "_epoch", epoch)
    killed = distill.train(config, teachers, tmp_path / "killed", resume=True, progress=False)

    assert (killed / WEIGHTS).read_bytes() == (whole / WEIGHTS).read_bytes()
    assert (killed / RECORD).read_text() == (whole / RECORD).read_text()
    rows_whole, rows_killed = read_csv(whole / "metrics.csv"), read_csv(killed / "metrics.csv")
    assert rows_whole == rows_killed and len(rows_whole["step"]) == config.epochs


# ---- evaluation ----
def test_a_student_equal_to_its_teacher_meets_the_bar_exactly(tmp_path: Path) -> None:
    teacher_dir = make_teacher(tmp_path / "teacher8", 8, env=F8_ONLY)
    teacher = load_teachers([teacher_dir])
    copy = tmp_path / "copy"
    write_artifact(
        copy,
        stage="distill",
        kind="actor",
        files={WEIGHTS: state_bytes(teacher.actors[8])},
        config=TINY.to_dict(),
        upstream=teacher.upstream(),
        env=F8_ONLY.to_dict(),
        network=teacher.actors[8].spec(),
    )
    (result,) = distill.evaluate(copy, [teacher_dir], episodes=6, seed=7).values()
    assert result["action_mse"] == 0.0
    assert result["student"] == result["teacher"]
    assert result["penalty_ratio"] == 1.0 and result["meets_bar"]
    with pytest.raises(ConfigError, match="trained on episodes of seeds 0 and 1"):
        distill.evaluate(copy, [teacher_dir], episodes=6, seed=TINY.seed)


def test_evaluation_reports_every_formation(teachers: dict[int, Path], tmp_path: Path) -> None:
    out = distill.train(TINY, teachers, tmp_path / "student", progress=False)
    results = distill.evaluate(out, teachers, episodes=4, seed=7)
    assert list(results) == [8, 4]
    for result in results.values():
        assert result["student"]["episodes"] == result["teacher"]["episodes"] == 4
        r_s, r_c = result["student"]["R"], result["teacher"]["R"]
        assert result["penalty_ratio"] == pytest.approx(r_s / r_c)
        assert result["meets_bar"] == (r_s >= r_c / 0.9)
        assert 0.0 < result["action_mse"] < 1.0
