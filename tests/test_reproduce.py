"""The reproduce pipeline: every stage, cached by its key, resumable."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest

from iamappo.artifacts import artifact_id
from iamappo.reproduce import PRESETS, STAGE_FILE, Pipeline

SMOKE = PRESETS["smoke"]
STAGES = ["teacher8", "teacher4", "student", "division", "at_ce", "at_il"]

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
    assert pipeline.ran == ["division", "at_il"]
    changed = dataclasses.replace(SMOKE, distill=dataclasses.replace(SMOKE.distill, epochs=3))
    pipeline = Pipeline(root, changed, progress=False)
    pipeline.run()
    assert pipeline.ran == ["student", "division", "at_ce", "at_il"]


def test_an_interrupted_stage_resumes_from_its_checkpoint(smoke_run: Path, tmp_path: Path) -> None:
    root = copy(smoke_run, tmp_path)
    before = artifact_id(root / "at_ce")["weights_sha256"]
    # killed after its last checkpoint, before the stage was recorded and the artifact written
    (root / "at_ce" / STAGE_FILE).unlink()
    (root / "at_ce" / "policy.safetensors").unlink()
    pipeline = Pipeline(root, SMOKE, progress=False)
    pipeline.run()
    assert pipeline.ran == ["at_ce"]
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
    assert pipeline.ran == ["teacher4", "student", "division", "at_ce", "at_il"]
    rows = (root / "teacher4" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 15  # 2,400 env-steps of 160 each, none left from the first run


def test_seeds_reach_every_stage() -> None:
    seeded = SMOKE.with_seed(7)
    assert {seeded.teacher8.seed, seeded.distill.seed, seeded.imitation.seed} == {7}
    assert seeded.finetune.seed == 7
