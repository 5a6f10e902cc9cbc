"""The reproduce pipeline: every stage, cached by its key, resumable."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch
from PIL import Image

from iamappo.cli import main
from iamappo.common.artifact import artifact_id
from iamappo.common.checkpoint import CheckpointError
from iamappo.evaluation.evaluate import evaluate_methods, validate_metrics
from iamappo.evaluation.methods import Artifacts
from iamappo.evaluation.shipped import export_policies
from iamappo.pipeline.reproduce import PRESETS, STAGE_FILE, Pipeline

SMOKE = PRESETS["smoke"]
STAGES = ["teacher8", "teacher4", "student", "division", "at_ce", "at_il", "evaluation", "report"]

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("reproduce") / "run"
    pipeline = Pipeline(root, SMOKE, progress=False)
    pipeline.run()
    assert pipeline.ran == STAGES
    return root


def copy(run: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(run, tmp_path / "run"))


def test_the_report_has_every_table_and_figure(smoke_run: Path) -> None:
    report = smoke_run / "report"
    text = (report / "report.md").read_text()
    for section in ("The paper's claims", "Fig. 3", "Fig. 4a", "Table III", "Fig. 4b"):
        assert section in text, section
    for claim in ("RAN-MAPPO is the worst", "CE-MAPPO beats IL-MAPPO", "IA-MAPPO within 10 %"):
        assert claim in text, claim
    images = [
        "fig3_returns.png",
        "fig4a_events.png",
        "fig4b_r_at.png",
        "curves_teacher8.png",
        "curves_teacher4.png",
        "curves_student.png",
        "curves_division.png",
    ]
    for name in images:
        assert Image.open(report / name).size[0] > 300, name
        assert f"]({name})" in text, name
    gif = Image.open(report / "episode_IA.gif")
    assert gif.n_frames == SMOKE.env.episode_length // 2 + 1
    doc = json.loads((smoke_run / "evaluation" / "metrics.json").read_text())
    validate_metrics(doc)
    assert list(doc["methods"]) == ["RAN", "CE", "AT", "LF", "IL", "IA"]
    assert doc["episodes"] == SMOKE.episodes


def test_every_stage_writes_its_artifact_and_record(smoke_run: Path) -> None:
    for name in STAGES:
        record = json.loads((smoke_run / name / STAGE_FILE).read_text())
        assert record["stage"] == name and len(record["key"]) == 64
    for name in ("teacher8", "teacher4", "student", "at_ce", "at_il"):
        assert artifact_id(smoke_run / name)["stage"] in ("teacher", "student", "finetune")
    assert (smoke_run / "division" / "division.safetensors").exists()
    # each stage records the identities of what it read
    upstream = json.loads((smoke_run / "at_il" / STAGE_FILE).read_text())["upstream"]
    assert sorted(upstream) == ["division", "student"]


def test_a_second_run_reruns_nothing(smoke_run: Path, tmp_path: Path) -> None:
    root = copy(smoke_run, tmp_path)
    again = Pipeline(root, SMOKE, progress=False)
    again.run()
    assert again.ran == []


def test_a_changed_parameter_reruns_its_stage_and_what_depends_on_it(
    smoke_run: Path, tmp_path: Path
) -> None:
    root = copy(smoke_run, tmp_path)
    changed = dataclasses.replace(SMOKE, imitation=dataclasses.replace(SMOKE.imitation, lr=2e-3))
    pipeline = Pipeline(root, changed, progress=False)
    pipeline.run()
    assert pipeline.ran == ["division", "at_il", "evaluation", "report"]
    changed = dataclasses.replace(SMOKE, distill=dataclasses.replace(SMOKE.distill, epochs=3))
    pipeline = Pipeline(root, changed, progress=False)
    pipeline.run()
    assert pipeline.ran == ["student", "division", "at_ce", "at_il", "evaluation", "report"]


def test_an_interrupted_stage_resumes_from_its_checkpoint(smoke_run: Path, tmp_path: Path) -> None:
    root = copy(smoke_run, tmp_path)
    before = artifact_id(root / "at_ce")["weights_sha256"]
    # killed after its last checkpoint, before the stage was recorded and the artifact written
    (root / "at_ce" / STAGE_FILE).unlink()
    (root / "at_ce" / "policy.safetensors").unlink()
    pipeline = Pipeline(root, SMOKE, progress=False)
    pipeline.run()
    assert pipeline.ran == ["at_ce"]  # same weights, so the evaluation's key is unchanged
    assert artifact_id(root / "at_ce")["weights_sha256"] == before


def test_a_stage_interrupted_under_another_configuration_starts_again(
    smoke_run: Path, tmp_path: Path
) -> None:
    root = copy(smoke_run, tmp_path)
    (root / "teacher4" / STAGE_FILE).unlink()
    longer = dataclasses.replace(
        SMOKE, teacher4=dataclasses.replace(SMOKE.teacher4, total_env_steps=2_400)
    )
    pipeline = Pipeline(root, longer, progress=False)
    pipeline.run()
    assert pipeline.ran == STAGES[1:]
    rows = (root / "teacher4" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 15  # 2,400 env-steps of 160 each, none left from the first run


def test_seeds_reach_every_stage() -> None:
    seeded = SMOKE.with_seed(7)
    assert {seeded.teacher8.seed, seeded.distill.seed, seeded.imitation.seed} == {7}
    assert seeded.finetune.seed == 7


def test_the_commands_on_a_run(smoke_run: Path, tmp_path: Path, capsys) -> None:
    root = copy(smoke_run, tmp_path)
    assert main(["reproduce", "--preset", "smoke", "--out", str(root)]) == 0  # all cached
    printed = capsys.readouterr().out
    assert "RAN-MAPPO is the worst" in printed and "report.md" in printed
    out = tmp_path / "eval"
    assert main(["evaluate", "--run", str(root), "--methods", "CE", "IL", "--episodes", "4",
                 "--out", str(out)]) == 0  # fmt: skip
    assert list(json.loads((out / "metrics.json").read_text())["methods"]) == ["CE", "IL"]
    gif = tmp_path / "ce.gif"
    assert main(["render", "--run", str(root), "--method", "CE", "--out", str(gif)]) == 0
    assert Image.open(gif).n_frames == SMOKE.env.episode_length // 2 + 1
    assert main(["reproduce", "--preset", "fast", "--out", str(root)]) == 2
    assert "preset='fast'" in capsys.readouterr().err


def test_exported_policies_evaluate_and_render_from_their_new_home(
    smoke_run: Path, tmp_path: Path
) -> None:
    shipped = export_policies(smoke_run, tmp_path / "policies")
    files = sorted(p.relative_to(shipped).as_posix() for p in shipped.rglob("*") if p.is_file())
    assert "student/policy.safetensors" in files and "division/division.json" in files
    assert not any("checkpoints" in f or f.endswith(".csv") for f in files)  # weights + JSON
    result = evaluate_methods(Artifacts.in_run(shipped), episodes=4, seed=3)
    again = evaluate_methods(Artifacts.in_run(smoke_run), episodes=4, seed=3)
    for name in result.methods:  # moved artifacts are the same policies
        assert torch.equal(result.methods[name].returns, again.methods[name].returns), name
    with pytest.raises(CheckpointError, match="finish the run first"):
        export_policies(tmp_path / "nowhere", tmp_path / "x")


def test_a_corrupt_checkpoint_is_reported_not_deleted(smoke_run: Path, tmp_path: Path) -> None:
    root = copy(smoke_run, tmp_path)
    (root / "at_ce" / STAGE_FILE).unlink()
    newest = sorted((root / "at_ce" / "checkpoints").iterdir())[-1]
    weights = newest / "tensors.safetensors"
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte in the tensor data
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError):
        Pipeline(root, SMOKE, progress=False).run()
    assert newest.exists()  # the run is kept for the user to inspect or repair
