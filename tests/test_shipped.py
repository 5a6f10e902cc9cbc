"""The policies shipped in the package load, evaluate and render with no training."""

from pathlib import Path

import pytest
from PIL import Image

from iamappo.cli import main
from iamappo.common.artifact import read_artifact
from iamappo.common.errors import CheckpointError
from iamappo.evaluation.evaluate import evaluate_methods, read_metrics
from iamappo.evaluation.shipped import policies_dir, pretrained_artifacts
from iamappo.stages.finetune import SELECT_CE, SELECT_IL

pytestmark = pytest.mark.usefixtures("one_thread")


def test_every_method_runs_on_the_shipped_policies() -> None:
    result = evaluate_methods(pretrained_artifacts(), episodes=4, seed=5)
    assert list(result.methods) == [
        "RAN",
        "CE",
        "AT",
        "LF",
        "IL",
        "IA",
        "Scripted-CE",
        "Scripted-IL",
        "Local",
    ]
    assert result.env.episode_length == 200  # the paper preset's task


def test_the_shipped_metrics_are_those_of_the_shipped_policies() -> None:
    doc = read_metrics(policies_dir() / "evaluate")
    held = pretrained_artifacts().given()
    # IA's pi_s is select_il's: the paper preset's IA keeps AT's pi_s where it scores better;
    # AT's is select_ce's, the better of the preset's two AT fine-tunings
    assert held["finetune_ce"] == policies_dir() / SELECT_CE
    assert held["finetune_il"] == policies_dir() / SELECT_IL
    for field, where in held.items():
        assert doc["artifacts"][field] == read_artifact(where).identity(), field
    assert read_artifact(policies_dir() / "evaluate").upstream == doc["artifacts"]


def test_the_shipped_numbers_are_what_the_shipped_policies_score() -> None:
    shipped = read_metrics(policies_dir() / "evaluate")
    result = evaluate_methods(
        pretrained_artifacts(),
        names=["CE", "IA"],
        episodes=shipped["episodes"],
        seed=shipped["seed"],
    ).to_dict()
    # bit for bit on the machine kind that made them; on another CPU the floating point differs
    # in the last digits and some of the 600 episodes go another way (docs/training.md), so the
    # numbers must agree within half their 95 % CI: another policy or other episodes are far
    # outside it (IL against IA: 147 against a half-CI of 5.4)
    for name in ("CE", "IA"):
        got, want = result["methods"][name], shipped["methods"][name]
        half_ci = 0.5 * want["R_per_episode_ci95"]
        assert abs(got["R_per_episode"] - want["R_per_episode"]) <= half_ci, name
        assert got["collisions"] == pytest.approx(want["collisions"], rel=0.1), name
        assert got["comm_overall_kB"] == pytest.approx(want["comm_overall_kB"], rel=0.01), name


def test_evaluate_and_render_pretrained_from_the_command_line(tmp_path: Path, capsys) -> None:
    out = tmp_path / "eval"
    args = ["evaluate", "--pretrained", "--methods", "CE", "--episodes", "2", "--out", str(out)]
    assert main(args) == 0
    assert "CE" in (out / "metrics.md").read_text()
    gif = tmp_path / "ia.gif"
    assert main(["render", "--pretrained", "--method", "IA", "--out", str(gif)]) == 0
    assert Image.open(gif).n_frames == 101
    assert main(["render", "--method", "IA", "--out", str(gif)]) == 2  # neither --run nor it
    assert "--pretrained" in capsys.readouterr().err


def test_a_missing_shipped_file_is_named(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr("iamappo.evaluation.shipped.policies_dir", lambda: tmp_path)
    with pytest.raises(CheckpointError, match=r"lacks the stages \['distill'.*ships no pretrained"):
        pretrained_artifacts()
