"""The teacher stage: artifact round trip, evaluation, CLI, config errors."""

import json
from pathlib import Path

import pytest
import torch

from iamappo.cli import load_teacher_config, main
from iamappo.common.checkpoint import CheckpointError
from iamappo.env import ConfigError, FMAConfig
from iamappo.mappo import MAPPOConfig
from iamappo.stages.teacher import (
    POLICY_FILE,
    TeacherConfig,
    evaluate_teacher,
    load_policy,
    train_teacher,
)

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


def test_teacher_artifact_round_trips_and_evaluates(tmp_path: Path) -> None:
    out = train_teacher(TINY, tmp_path / "f4", progress=False)
    actor, meta = load_policy(out)
    assert meta["stage"] == "teacher" and meta["formation"] == 4
    assert TeacherConfig.from_dict({k: v for k, v in meta.items() if k != "stage"}) == TINY
    results = evaluate_teacher(out, episodes=5, seed=0)
    assert set(results) == {"teacher", "scripted", "random"}
    for summary in results.values():
        assert summary["episodes"] == 5 and 0.0 <= summary["formation_ok"] <= 1.0
    # the same seeds for every policy: the scripted controller beats random actions here too
    assert results["scripted"]["R"] > results["random"]["R"]
    assert torch.isfinite(actor.log_std).all()


def test_a_damaged_policy_is_refused(tmp_path: Path) -> None:
    out = train_teacher(TINY, tmp_path / "f4", progress=False)
    (out / POLICY_FILE).write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="train the stage first"):
        load_policy(out)
    meta = json.loads((out / "policy.json").read_text())
    meta["mappo"]["hidden_sizes"] = [16]
    (out / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError):
        load_policy(out)


def test_formation_must_be_one_of_the_envs() -> None:
    with pytest.raises(ConfigError, match=r"TeacherConfig\.formation=3"):
        TeacherConfig(formation=3)


def test_cli_overrides_go_to_their_section(tmp_path: Path) -> None:
    config = load_teacher_config(None, 4, ["env.episode_length=50", "mappo.num_envs=8"])
    assert config.env.episode_length == 50 and config.mappo.num_envs == 8
    assert config.formation == 4
    with pytest.raises(ConfigError, match=r"env\.FIELD=VALUE"):
        load_teacher_config(None, 8, ["episode_length=50"])
    with pytest.raises(ConfigError, match="num_env"):
        load_teacher_config(None, 8, ["mappo.num_env=8"])


def test_cli_trains_resumes_and_evaluates(tmp_path: Path, capsys) -> None:
    args = [
        "train-teacher",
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
    assert main(["evaluate-teacher", str(tmp_path / "f8"), "--episodes", "3"]) == 0
    table = capsys.readouterr().out
    assert "| teacher |" in table and "| scripted |" in table and "| random |" in table
    assert main(["evaluate-teacher", str(tmp_path / "missing")]) == 2


def test_a_teacher_can_optimise_one_reward_term_alone(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"TeacherConfig\.reward='R_x'"):
        TeacherConfig(reward="R_x")
    config = TeacherConfig.from_dict({**TINY.to_dict(), "reward": "R_e"})
    out = train_teacher(config, tmp_path / "r_e", progress=False)
    _, meta = load_policy(out)
    assert meta["reward"] == "R_e"


@pytest.mark.slow
def test_an_f4_teacher_beats_random_actions(tmp_path: Path) -> None:
    # ~2.5 min on 2 cores; shorter runs pass through a phase where the swarm flees out of the area
    config = TeacherConfig(formation=4, mappo=MAPPOConfig(total_env_steps=1_000_000))
    out = train_teacher(config, tmp_path / "f4", progress=False)
    results = evaluate_teacher(out, episodes=100, seed=7)
    teacher, rand = results["teacher"], results["random"]
    assert teacher["R"] > 0.7 * rand["R"]  # at least 30 % less penalty
    assert teacher["collisions"] < 0.5 * rand["collisions"]
