"""Fault injection: a process killed during any write the package makes loses nothing.

A driver (written into ``tmp_path``, run with ``python``) wraps ``os.replace`` and ``os.rename``
so that the N-th move onto a path that matches a pattern kills the process with SIGKILL before
the move happens: the temporary file is written, the final one is not, and no ``finally`` or
``atexit`` runs. Every file the package writes reaches its name through one of those two calls
(``common.files.write_atomic`` for records, weights, logs and reports; ``os.rename`` for
checkpoint directories), so a pattern reaches every kind of write. The driver then runs the
smoke pipeline (or one smoke stage); the test runs it again, unpatched, and compares the result
with an unbroken run: the sha256 of every ``weights.safetensors``, every ``metrics.csv`` row
(but for the wall-time columns), ``metrics.json`` (but for wall times) and ``report.md``.
Nothing in the library is patched or hooked.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest

from iamappo.common.artifact import RECORD, WEIGHTS, read_artifact
from iamappo.common.checkpoint import latest_checkpoint, load_checkpoint
from iamappo.common.files import sha256_file
from iamappo.common.runlog import RunLog
from iamappo.pipeline.presets import PRESETS, STAGES
from iamappo.pipeline.reproduce import Pipeline
from iamappo.stages import teacher

pytestmark = pytest.mark.usefixtures("one_thread")

SMOKE = PRESETS["smoke"]
TEACHER = SMOKE.teacher4.replace(mappo={"checkpoint_every": 2})
"""The smoke teacher with a checkpoint every 2 of its 13 iterations (so old ones are pruned)."""
TRAINED = ("teacher8", "teacher4", "distill", "imitate", "finetune_ce", "finetune_il")

DRIVER = textwrap.dedent(
    '''
    """driver.py WHAT OUT [PATTERN N]: run WHAT into OUT; with PATTERN, SIGKILL this process at
    the N-th os.replace / os.rename onto a path matching PATTERN, before the move."""
    import json, os, re, signal, sys

    what, out = sys.argv[1], sys.argv[2]
    pattern, nth = (sys.argv[3], int(sys.argv[4])) if len(sys.argv) > 3 else (None, 0)
    seen = 0

    def killing(move):
        def wrapped(src, dst, *args, **kwargs):
            global seen
            if pattern is not None and re.search(pattern, os.fspath(dst).replace(os.sep, "/")):
                seen += 1
                if seen == nth:
                    os.kill(os.getpid(), signal.SIGKILL)
            return move(src, dst, *args, **kwargs)
        return wrapped

    os.replace, os.rename = killing(os.replace), killing(os.rename)

    import torch
    torch.set_num_threads(1)
    if what == "reproduce":
        from iamappo.pipeline.reproduce import reproduce
        reproduce(out, "smoke", progress=False)
    else:
        from iamappo.stages import teacher
        config = teacher.TeacherConfig.from_dict(json.loads(what))
        teacher.train(config, out, resume=True, progress=False)
    print("done")
    '''
)


def drive(tmp_path: Path, what: str, out: Path, kill: tuple[str, int] | None = None) -> int:
    """Run the driver; return its exit status (-SIGKILL when the kill point was reached)."""
    driver = tmp_path / "driver.py"
    if not driver.exists():
        driver.write_text(DRIVER)
    argv = [sys.executable, str(driver), what, str(out)]
    if kill is not None:
        argv += [kill[0], str(kill[1])]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=600)
    if done.returncode not in (0, -signal.SIGKILL):
        raise AssertionError(f"the driver failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return done.returncode


def rows(path: Path) -> list[dict[str, str]]:
    """A metrics.csv's rows as written (strings), without the wall-time columns."""
    with path.open(newline="") as f:
        return [
            {k: v for k, v in row.items() if not k.startswith("time/")} for row in csv.DictReader(f)
        ]


def without_times(node: Any) -> Any:
    """A JSON document without its wall times (``wall_time_s``), which no two runs share."""
    if isinstance(node, dict):
        return {k: without_times(v) for k, v in node.items() if k != "wall_time_s"}
    if isinstance(node, list):
        return [without_times(v) for v in node]
    return node


def assert_same_stage(got: Path, want: Path) -> None:
    """A training stage's weights (sha256), metrics rows and final checkpoint step are the
    unbroken run's, its record reads back, and no temporary file is left beside them."""
    assert read_artifact(got).files == read_artifact(want).files, got.name
    assert sha256_file(got / WEIGHTS) == sha256_file(want / WEIGHTS), got.name
    assert rows(got / "metrics.csv") == rows(want / "metrics.csv"), got.name
    assert load_checkpoint(latest_checkpoint(got))[2] == load_checkpoint(latest_checkpoint(want))[2]
    assert not [p.name for p in got.iterdir() if ".tmp-" in p.name], got.name
    assert not [p.name for p in (got / "checkpoints").iterdir() if p.name.startswith(".tmp-")]


# ---- metrics.csv: trimmed on resume by writing a new file and renaming it ----
def test_a_trim_that_fails_halfway_leaves_metrics_csv_as_it_was(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = RunLog(tmp_path, ["x"], tensorboard=False)
    for step in range(1, 6):
        log.log(step, {"x": float(step)})
    before = (tmp_path / "metrics.csv").read_bytes()

    def dies(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt  # what a kill during the rewrite leaves behind

    monkeypatch.setattr(csv.DictWriter, "writerows", dies)
    monkeypatch.setattr(csv.DictWriter, "writerow", dies)
    with pytest.raises(KeyboardInterrupt):
        RunLog(tmp_path, ["x"], resume_step=3, tensorboard=False)
    assert (tmp_path / "metrics.csv").read_bytes() == before
    monkeypatch.undo()
    RunLog(tmp_path, ["x"], resume_step=3, tensorboard=False)
    assert [r["step"] for r in rows(tmp_path / "metrics.csv")] == ["1", "2", "3"]


def test_a_trim_keeps_only_whole_rows_up_to_the_checkpoint(tmp_path: Path) -> None:
    (tmp_path / "metrics.csv").write_text("step,x\n1,1.0\n2,2.0\n1\n3,3.0\n4,4.0\nabc,5\n5,5.0")
    RunLog(tmp_path, ["x"], resume_step=4, tensorboard=False)
    assert rows(tmp_path / "metrics.csv") == [{"step": str(i), "x": f"{i}.0"} for i in range(1, 5)]


# ---- one smoke stage: killed at a checkpoint, then during the trim of its resume ----
@pytest.fixture(scope="module")
def unbroken_teacher(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("unbroken") / "teacher8"
    teacher.train(TEACHER, out, progress=False)
    return out


TEACHER_KILLS = {
    "checkpoint_then_trim": [(r"checkpoints/step_\d+$", 3), (r"/metrics\.csv$", 1)],
    "first_log": [(r"/metrics\.csv$", 1)],
    "pruning": [(r"checkpoints/\.tmp-step_\d+-[0-9a-f]+$", 1)],
    "last_checkpoint": [(r"checkpoints/step_0+13$", 1)],
    "weights": [(r"/weights\.safetensors$", 1)],
    "record": [(r"/artifact\.json$", 1)],
}


@pytest.mark.parametrize(
    "kills",
    [
        pytest.param(
            kills, id=name, marks=[] if name == "checkpoint_then_trim" else pytest.mark.slow
        )
        for name, kills in TEACHER_KILLS.items()
    ],
)
def test_a_stage_killed_during_a_write_resumes_with_nothing_lost(
    kills: list[tuple[str, int]], unbroken_teacher: Path, tmp_path: Path
) -> None:
    out = tmp_path / "teacher8"
    what = json.dumps(TEACHER.to_dict())
    for kill in kills:
        assert drive(tmp_path, what, out, kill) == -signal.SIGKILL, f"never reached {kill}"
        assert not (out / RECORD).exists()
    assert drive(tmp_path, what, out) == 0
    assert_same_stage(out, unbroken_teacher)
    steps = [r["step"] for r in rows(out / "metrics.csv")]
    assert steps == [str(i) for i in range(1, 14)]  # every row, once


# ---- the whole smoke pipeline, killed during each kind of write ----
# (smoke stages save one checkpoint, their last: the trim of a resume is the single stage's case)
@pytest.fixture(scope="module")
def unbroken_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    where = tmp_path_factory.mktemp("unbroken_run")
    assert drive(where, "reproduce", where / "run") == 0
    return where / "run"


PIPELINE_KILLS = {
    "pipeline_marker": [(r"/pipeline\.json$", 1)],
    "first_log": [(r"teacher8/metrics\.csv$", 1)],
    "first_checkpoint": [(r"checkpoints/step_\d+$", 1)],
    "teacher4_checkpoint_then_its_new_log": [  # no checkpoint left: it starts again
        (r"teacher4/checkpoints/step_\d+$", 1),
        (r"teacher4/metrics\.csv$", 1),
    ],
    "teacher8_weights": [(r"teacher8/weights\.safetensors$", 1)],
    "teacher8_record": [(r"teacher8/artifact\.json$", 1)],
    "distill_checkpoint": [(r"distill/checkpoints/step_\d+$", 1)],
    "distill_weights": [(r"distill/weights\.safetensors$", 1)],
    "imitate_checkpoint_then_its_new_log": [
        (r"imitate/checkpoints/step_\d+$", 1),
        (r"imitate/metrics\.csv$", 1),
    ],
    "imitate_record": [(r"imitate/artifact\.json$", 1)],
    "finetune_ce_weights": [(r"finetune_ce/weights\.safetensors$", 1)],
    "finetune_il_checkpoint": [(r"finetune_il/checkpoints/step_\d+$", 1)],
    "evaluate_metrics_json": [(r"evaluate/metrics\.json$", 1)],
    "evaluate_metrics_csv": [(r"evaluate/metrics\.csv$", 1)],
    "evaluate_record": [(r"evaluate/artifact\.json$", 1)],
    "report_md": [(r"report/report\.md$", 1)],
    "report_record": [(r"report/artifact\.json$", 1)],
}


@pytest.mark.slow
@pytest.mark.parametrize("kills", list(PIPELINE_KILLS.values()), ids=list(PIPELINE_KILLS))
def test_reproduce_killed_during_a_write_resumes_with_nothing_lost(
    kills: list[tuple[str, int]], unbroken_run: Path, tmp_path: Path
) -> None:
    root = tmp_path / "run"
    for kill in kills:
        assert drive(tmp_path, "reproduce", root, kill) == -signal.SIGKILL, f"never reached {kill}"
        assert not (root / "report" / RECORD).exists()
    assert drive(tmp_path, "reproduce", root) == 0
    for name in TRAINED:
        assert_same_stage(root / name, unbroken_run / name)
    got = json.loads((root / "evaluate" / "metrics.json").read_text())
    want = json.loads((unbroken_run / "evaluate" / "metrics.json").read_text())
    assert without_times(got) == without_times(want)
    report = (root / "report" / "report.md").read_text()
    assert report == (unbroken_run / "report" / "report.md").read_text()
    for name in ("evaluate", "report"):
        assert not [p.name for p in (root / name).iterdir() if ".tmp-" in p.name], name
    again = Pipeline(root, SMOKE, progress=False)
    again.run()
    assert again.ran == []  # every stage's record reads back and is current
    assert sorted(STAGES) == sorted(p.name for p in root.iterdir() if p.is_dir())
