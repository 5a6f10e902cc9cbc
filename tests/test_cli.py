"""The command line: demo output files and configuration errors."""

from PIL import Image

from iamappo.cli import main, parse_overrides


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
