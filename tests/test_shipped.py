"""The policies shipped in the package load, evaluate and render with no training."""

import json
from pathlib import Path

import pytest
from PIL import Image

from iamappo.cli import main
from iamappo.common.checkpoint import CheckpointError
from iamappo.evaluation.evaluate import evaluate_methods, validate_metrics
from iamappo.evaluation.shipped import policies_dir, pretrained_artifacts

pytestmark = pytest.mark.usefixtures("one_thread")


def test_every_method_runs_on_the_shipped_policies() -> None:
    result = evaluate_methods(pretrained_artifacts(), episodes=4, seed=5)
    assert list(result.methods) == ["RAN", "CE", "AT", "LF", "IL", "IA"]
    assert result.env.episode_length == 200  # the paper preset's task


def test_the_shipped_metrics_are_those_of_the_shipped_policies() -> None:
    doc = json.loads((policies_dir() / "evaluation" / "metrics.json").read_text())
    validate_metrics(doc)
    identities = doc["artifacts"]
    for stage in ("student", "at_ce", "at_il"):
        shipped = json.loads((policies_dir() / stage / "policy.json").read_text())
        assert identities[stage]["weights_sha256"] == shipped["weights_sha256"], stage
    division = json.loads((policies_dir() / "division" / "division.json").read_text())
    assert identities["division"]["weights_sha256"] == division["weights_sha256"]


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
    with pytest.raises(CheckpointError, match=r"student/policy.safetensors.*ships no pretrained"):
        pretrained_artifacts()
