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
from iamappo.common.artifact import RECORD, WEIGHTS, read_artifact
from iamappo.common.errors import CheckpointError
from iamappo.evaluation.evaluate import evaluate_methods, read_metrics
from iamappo.evaluation.methods import Artifacts
from iamappo.evaluation.shipped import export_policies
from iamappo.pipeline.presets import PRESETS, STAGES
from iamappo.pipeline.reproduce import Pipeline

SMOKE = PRESETS["smoke"]

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("reproduce") / "run"
    pipeline = Pipeline(root, SMOKE, progress=False)
    pipeline.run()
    assert pipeline.ran == list(STAGES)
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
        "curves_distill.png",
        "curves_imitate.png",
    ]
    for name in images:
        assert Image.open(report / name).size[0] > 300, name
        assert f"]({name})" in text, name
    gif = Image.open(report / "episode_IA.gif")
    assert gif.n_frames == SMOKE.env.episode_length // 2 + 1
    doc = read_metrics(smoke_run / "evaluate")
    assert list(doc["methods"]) == ["RAN", "CE", "AT", "LF", "IL", "IA"]
    assert doc["episodes"] == SMOKE.episodes


def test_every_stage_writes_one_record_named_for_its_stage(smoke_run: Path) -> None:
    stage = {"teacher8": "teacher", "teacher4": "teacher", "finetune_ce": "finetune"}
    stage |= {"finetune_il": "finetune"}
    kinds = {"imitate": "division_policy", "evaluate": "metrics", "report": "report"}
    for name in STAGES:
        record = read_artifact(smoke_run / name)
        assert record.stage == stage.get(name, name), name
        assert record.kind == kinds.get(name, "actor"), name
    # each stage records the identities of what it read
    upstream = read_artifact(smoke_run / "finetune_il").upstream
    assert upstream == {u: read_artifact(smoke_run / u).identity() for u in ("distill", "imitate")}
    assert sorted(read_artifact(smoke_run / "evaluate").upstream) == [
        "distill",
        "finetune_ce",
        "finetune_il",
        "imitate",
    ]


def test_a_second_run_reruns_nothing(smoke_run: Path, tmp_path: Path) -> None:
    root = copy(smoke_run, tmp_path)
    again = Pipeline(root, SMOKE, progress=False)
    again.run()
    assert again.ran == []


def test_a_changed_parameter_reruns_its_stage_and_what_depends_on_it(
    smoke_run: Path, tmp_path: Path
) -> None:
    root = copy(smoke_run, tmp_path)
    changed = dataclasses.replace(SMOKE, imitate=SMOKE.imitate.replace(lr=2e-3))
    pipeline = Pipeline(root, changed, progress=False)
    pipeline.run()
    assert pipeline.ran == ["imitate", "finetune_il", "evaluate", "report"]
    changed = dataclasses.replace(SMOKE, distill=SMOKE.distill.replace(epochs=3))
    pipeline = Pipeline(root, changed, progress=False)
    pipeline.run()
    assert pipeline.ran == list(STAGES[2:])


def test_a_stage_replaced_behind_the_cache_is_run_again(smoke_run: Path, tmp_path: Path) -> None:
    root = copy(smoke_run, tmp_path)
    weights = root / "teacher4" / WEIGHTS
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF  # the weights no longer match their record
    weights.write_bytes(bytes(data))
    pipeline = Pipeline(root, SMOKE, progress=False)
    pipeline.run()
    assert pipeline.ran[0] == "teacher4"
    assert read_artifact(root / "teacher4").files == read_artifact(smoke_run / "teacher4").files


def test_an_interrupted_stage_resumes_from_its_checkpoint(smoke_run: Path, tmp_path: Path) -> None:
    root = copy(smoke_run, tmp_path)
    before = read_artifact(root / "finetune_ce").identity()
    # killed after its last checkpoint, before the artifact and its record were written
    (root / "finetune_ce" / RECORD).unlink()
    (root / "finetune_ce" / WEIGHTS).unlink()
    pipeline = Pipeline(root, SMOKE, progress=False)
    pipeline.run()
    assert pipeline.ran == ["finetune_ce"]  # same weights: the evaluation's upstream is unchanged
    assert read_artifact(root / "finetune_ce").identity() == before


def test_a_stage_interrupted_under_another_configuration_starts_again(
    smoke_run: Path, tmp_path: Path
) -> None:
    root = copy(smoke_run, tmp_path)
    (root / "teacher4" / RECORD).unlink()
    longer = dataclasses.replace(
        SMOKE, teacher4=SMOKE.teacher4.replace(mappo={"total_env_steps": 2_400})
    )
    pipeline = Pipeline(root, longer, progress=False)
    pipeline.run()
    assert pipeline.ran == list(STAGES[1:])
    rows = (root / "teacher4" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 15  # 2,400 env-steps of 160 each, none left from the first run


def test_seeds_reach_every_stage() -> None:
    seeded = SMOKE.with_seed(7)
    assert {seeded.teacher8.mappo.seed, seeded.teacher4.mappo.seed, seeded.distill.seed} == {7}
    assert {seeded.imitate.seed, seeded.finetune_ce.mappo.seed} == {7}
    assert seeded.finetune_il.mappo.seed == 7 and seeded.eval_seed == 12345 + 7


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
    assert "invalid choice: 'fast'" in capsys.readouterr().err


def test_exported_policies_evaluate_and_render_from_their_new_home(
    smoke_run: Path, tmp_path: Path
) -> None:
    shipped = export_policies(smoke_run, tmp_path / "policies")
    files = sorted(p.relative_to(shipped).as_posix() for p in shipped.rglob("*") if p.is_file())
    assert "distill/weights.safetensors" in files and "imitate/artifact.json" in files
    assert not any("checkpoints" in f or "tensorboard" in f for f in files)  # recorded files only
    assert "distill/metrics.csv" not in files
    result = evaluate_methods(Artifacts.in_run(shipped), episodes=4, seed=3)
    again = evaluate_methods(Artifacts.in_run(smoke_run), episodes=4, seed=3)
    for name in result.methods:  # moved artifacts are the same policies
        assert torch.equal(result.methods[name].returns, again.methods[name].returns), name
    with pytest.raises(CheckpointError, match=r"nowhere.distill is not a directory"):
        export_policies(tmp_path / "nowhere", tmp_path / "x")


def test_a_corrupt_checkpoint_is_reported_not_deleted(smoke_run: Path, tmp_path: Path) -> None:
    root = copy(smoke_run, tmp_path)
    (root / "finetune_ce" / RECORD).unlink()
    newest = sorted((root / "finetune_ce" / "checkpoints").iterdir())[-1]
    weights = newest / "tensors.safetensors"
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte in the tensor data
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError):
        Pipeline(root, SMOKE, progress=False).run()
    assert newest.exists()  # the run is kept for the user to inspect or repair
