"""The command line: demo output files, the stages' commands and configuration errors."""

import json

import torch
from PIL import Image

from iamappo.cli import main, parse_overrides
from iamappo.common.networks import GaussianActor
from iamappo.env.config import FMAConfig
from iamappo.stages.distill import load_student
from iamappo.stages.finetune import load_finetuned
from iamappo.stages.imitate import load_division
from iamappo.stages.teacher import TeacherConfig, save_policy


def test_demo_writes_a_gif_and_a_reward_plot(tmp_path, capsys) -> None:
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--episodes", "2", "episode_length=20"])
    assert rc == 0
    gif = Image.open(out / "demo.gif")
    assert gif.n_frames == 11  # initial state + every 2nd of 20 steps
    assert Image.open(out / "demo_rewards.png").size[0] > 0
    printed = capsys.readouterr().out
    assert "CE/RAN-MAPPO" in printed and "demo.gif" in printed


def test_unknown_override_exits_2_naming_the_field(capsys) -> None:
    assert main(["demo", "num_agnets=3"]) == 2
    assert "num_agnets" in capsys.readouterr().err


def test_overrides_are_parsed_as_yaml() -> None:
    assert parse_overrides(["a=1", "b=[1, 2]", "c=.inf", "d=chase_nearest"]) == {
        "a": 1,
        "b": [1, 2],
        "c": float("inf"),
        "d": "chase_nearest",
    }


def test_comm_prints_table_iii(capsys) -> None:
    assert main(["comm", "--episodes", "2", "episode_length=10"]) == 0
    assert "| centralised | 0.72 | 0.01 |" in capsys.readouterr().out


def test_the_hierarchy_stages_chain_through_their_directories(tmp_path, capsys) -> None:
    env = FMAConfig(episode_length=10)
    teachers = []
    for c in (8, 4):
        meta = {"stage": "teacher", **TeacherConfig(formation=c, env=env).to_dict()}
        teachers.append(str(tmp_path / f"t{c}"))
        torch.manual_seed(c)
        save_policy(teachers[-1], GaussianActor(env.team_obs_dim, 2, (64, 64), -0.5), meta)
    s, i, f = (str(tmp_path / d) for d in ("student", "division", "ia"))
    small = ["episodes_per_teacher=2", "holdout_episodes=1", "num_envs=2", "epochs=2"]
    assert main(["distill", "--teachers", *teachers, "--out", s, "--episodes", "4", *small]) == 0
    printed = capsys.readouterr().out
    assert "F8: action MSE" in printed and "F4: action MSE" in printed
    load_student(s, teachers)  # records exactly these teachers
    small = ["episodes=4", "heldout_episodes=2", "epochs=2"]
    assert main(["imitate", "--student", s, "--out", i, "--episodes", "4", *small]) == 0
    assert "agreement/F8" in capsys.readouterr().out
    assert json.loads((tmp_path / "division" / "division.json").read_text())["upstream"]
    tune = ["mappo.total_env_steps=40", "mappo.num_envs=4", "mappo.rollout_steps=5"]
    assert main(["finetune", "--division", "il", "--student", s, "--out", f, *tune]) == 2
    assert "division_dir" in capsys.readouterr().err
    args = ["finetune", "--division", "il", "--student", s, "--division-dir", i, "--out", f]
    assert main([*args, *tune]) == 0
    load_finetuned(f, s, i)
    load_division(i)
    assert main([*args, *tune]) == 1  # the run exists: refused without --resume
    assert "already holds a run" in capsys.readouterr().err
