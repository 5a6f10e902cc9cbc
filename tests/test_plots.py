"""Learning-curve plots from metrics.csv."""

import math
from pathlib import Path

import pytest
from PIL import Image

from iamappo.cli import main
from iamappo.common.artifact import RECORD, write_artifact
from iamappo.common.runlog import RunLog
from iamappo.evaluation.plots import CURVES, plot_curves, smooth, stage_of


def test_smooth_is_a_trailing_mean_over_finite_values() -> None:
    got = smooth([math.nan, 1.0, 3.0, math.nan, 5.0, 7.0], window=2)
    assert math.isnan(got[0])
    assert got[1:] == [1.0, 2.0, 2.0, 4.0, 6.0]


def write_run(path: Path, columns: tuple[str, ...], rows: int = 5) -> Path:
    log = RunLog(path, columns, tensorboard=False)
    for step in range(1, rows + 1):
        log.log(step, {c: float(step * (k + 1)) for k, c in enumerate(columns)})
    log.close()
    return path


def test_plot_draws_one_panel_per_column_and_names_missing_columns(tmp_path: Path) -> None:
    run = write_run(tmp_path / "run", ("episode/R", "env_steps"))
    out = plot_curves({"a": run, "b": run}, tmp_path / "c.png", ["episode/R", "env_steps"])
    width, height = Image.open(out).size
    assert width > 1.8 * height  # two panels side by side
    with pytest.raises(ValueError, match=r"no column\(s\) \['episode/R_at'\]"):
        plot_curves({"a": run}, tmp_path / "d.png", ["episode/R_at"])


def test_stage_is_read_from_the_header(tmp_path: Path) -> None:
    assert set(CURVES) == {"teacher", "distill", "imitate", "finetune"}
    assert stage_of(write_run(tmp_path / "s", ("loss/distill", "holdout/mse"))) == "distill"
    assert stage_of(write_run(tmp_path / "i", ("loss/train", "agreement/heldout"))) == "imitate"
    assert stage_of(write_run(tmp_path / "t", ("episode/R",))) == "teacher"


@pytest.mark.parametrize("stage, expected", [("finetune", "finetune"), ("teacher", "teacher")])
def test_a_mappo_runs_stage_is_read_from_its_record(
    tmp_path: Path, stage: str, expected: str
) -> None:
    run = write_run(tmp_path / "run", ("episode/R", "episode/R_at"))
    assert stage_of(run) == "teacher"  # still training: no record yet
    write_artifact(run, stage=stage, kind="actor", files={}, config={}, upstream={})
    assert stage_of(run) == expected
    (run / RECORD).write_text("[]")  # not a record: read as still training
    assert stage_of(run) == "teacher"


def test_plot_command(tmp_path: Path, capsys) -> None:
    run = write_run(tmp_path / "s", ("loss/distill", "holdout/mse"))
    assert main(["plot", str(run), "--out", str(tmp_path / "s.png")]) == 0
    assert (tmp_path / "s.png").stat().st_size > 0
    assert main(["plot", str(run), "--labels", "a", "b", "--out", str(tmp_path / "x.png")]) == 2
    assert "--labels" in capsys.readouterr().err
