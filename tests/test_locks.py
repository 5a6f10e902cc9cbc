"""Run-directory locks: one writer per directory, refused at once, never left stale by a kill.

Another process holds a lock through ``held_elsewhere`` (a small ``python -c`` that takes the
locks, says so and sleeps until it is killed with SIGKILL), so every refusal here is a real
refusal between two processes; nothing in the library is patched.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from iamappo.cli import main
from iamappo.common import lock
from iamappo.common.errors import LockError
from iamappo.common.run import Run
from iamappo.pipeline.presets import PRESETS
from iamappo.pipeline.reproduce import Pipeline
from iamappo.stages import teacher

pytestmark = pytest.mark.usefixtures("one_thread")

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}

HOLD = textwrap.dedent(
    """
    import sys, time
    from iamappo.common.lock import hold
    for directory in sys.argv[1:]:
        hold(directory)
    print("held", flush=True)
    time.sleep(600)
    """
)

TRY = textwrap.dedent(
    """
    import sys
    from iamappo.common.errors import LockError
    from iamappo.common.lock import hold
    try:
        for directory in sys.argv[1:]:
            hold(directory)
    except LockError as err:
        sys.exit(f"refused: {err}")
    print("held")
    """
)

TINY = ["env.episode_length=8", "mappo.num_envs=4", "mappo.rollout_steps=8"]
TINY += ["mappo.num_minibatches=2", "mappo.update_epochs=1", "mappo.hidden_sizes=[8]"]


@contextlib.contextmanager
def held_elsewhere(*directories: Path) -> Iterator[subprocess.Popen[str]]:
    """Another process that holds the locks of ``directories`` until the block ends, when it is
    killed with SIGKILL (so it never releases them itself)."""
    other = subprocess.Popen(
        [sys.executable, "-c", HOLD, *map(str, directories)],
        stdout=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    try:
        assert other.stdout is not None and other.stdout.readline() == "held\n"
        yield other
    finally:
        other.kill()
        other.wait()


def elsewhere(*directories: Path) -> subprocess.CompletedProcess[str]:
    """Another process tries to take the locks of ``directories`` (exit 0: it got them)."""
    return subprocess.run(
        [sys.executable, "-c", TRY, *map(str, directories)],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=60,
    )


# ---- the lock itself ----
def test_a_second_writer_is_refused_at_once_naming_the_holder(tmp_path: Path) -> None:
    run = tmp_path / "run"
    with held_elsewhere(run) as other:
        start = time.monotonic()
        with pytest.raises(LockError, match=rf"in use by process {other.pid}\b") as refused:
            lock.hold(run)
        assert time.monotonic() - start < 1.0  # refused, not waited for
        assert "\n" not in str(refused.value) and str(run) in str(refused.value)
        assert (run / lock.LOCK).read_text().split() == [str(other.pid)]
        assert not lock.is_held(run)


def test_a_holder_killed_with_sigkill_leaves_no_stale_lock(tmp_path: Path) -> None:
    run = tmp_path / "run"
    with held_elsewhere(run):
        pass  # killed -9: the OS drops its lock, the lock file stays
    assert (run / lock.LOCK).exists()
    lock.hold(run)
    try:
        assert (run / lock.LOCK).read_text().split() == [str(os.getpid())]
    finally:
        lock.release(run)


def test_a_process_takes_its_own_lock_again_and_its_stages_locks(tmp_path: Path) -> None:
    root, stage = tmp_path / "run", tmp_path / "run" / "teacher8"
    lock.hold(root)
    try:
        lock.hold(root)  # again, through another spelling of the same directory
        lock.hold(tmp_path / "run" / "." / "teacher8" / "..")
        lock.hold(stage)  # a stage under a run this process holds: another lock file
        assert lock.is_held(root) and lock.is_held(stage)
        for directory in (root, stage):
            tried = elsewhere(directory)
            assert tried.returncode != 0 and f"process {os.getpid()}" in tried.stderr
    finally:
        lock.release(stage)
        lock.release(root)
    assert not lock.is_held(root)
    assert elsewhere(root, stage).returncode == 0


def test_holding_gives_back_only_what_it_took(tmp_path: Path) -> None:
    run = tmp_path / "run"
    with lock.holding(run):
        assert lock.is_held(run)
    assert not lock.is_held(run)
    lock.hold(run)
    try:
        with lock.holding(run):
            pass
        assert lock.is_held(run)  # held before the block: still held after it
    finally:
        lock.release(run)


def test_a_lock_whose_directory_was_deleted_is_taken_again(tmp_path: Path) -> None:
    run = tmp_path / "run"
    lock.hold(run)
    try:
        shutil.rmtree(run)
        assert not lock.is_held(run)  # what this process held is gone with the directory
        lock.hold(run)
        assert (run / lock.LOCK).exists() and elsewhere(run).returncode != 0
    finally:
        lock.release(run)


def test_clear_empties_a_held_directory_but_keeps_its_lock(tmp_path: Path) -> None:
    run = tmp_path / "run"
    with lock.holding(run):
        (run / "checkpoints" / "step_1").mkdir(parents=True)
        (run / "metrics.csv").write_text("step\n")
        lock.clear(run)
        assert [p.name for p in run.iterdir()] == [lock.LOCK]
        assert elsewhere(run).returncode != 0
    with pytest.raises(RuntimeError, match="does not hold"):
        lock.clear(run)


# ---- every writer takes it ----
def test_every_writer_is_refused_while_another_process_writes_there(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    config = teacher.TeacherConfig.from_dict({})  # never trained: refused first
    with held_elsewhere(run) as other:
        says = rf"in use by process {other.pid}\b"
        with pytest.raises(LockError, match=says):
            Run(run, {}, ["x"], total=1, progress=False)
        with pytest.raises(LockError, match=says):
            Run.check_start(run, resume=True)
        with pytest.raises(LockError, match=says):
            teacher.train(config, run, progress=False)
        with pytest.raises(LockError, match=says):
            Pipeline(run, PRESETS["smoke"], progress=False).run()
        assert sorted(p.name for p in run.iterdir()) == [lock.LOCK]  # nothing written
        rc = main(["teacher", "--formation", "4", "--out", str(run), *TINY])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and f"process {other.pid}" in err, err
    with (
        held_elsewhere(run / "teacher8") as other,  # a stage of a run, by another command
        pytest.raises(LockError, match=rf"teacher8 is in use by process {other.pid}\b"),
    ):
        Pipeline(run, PRESETS["smoke"], progress=False).run()


def test_two_reproduce_runs_on_one_directory_the_second_is_refused_at_once(
    tmp_path: Path,
) -> None:
    # the command: iamappo reproduce --preset smoke --out runs/c & ...; the same again
    root = tmp_path / "c"
    command = [sys.executable, "-m", "iamappo.cli", "reproduce", "--preset", "smoke"]
    first = subprocess.Popen(
        [*command, "--out", str(root)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=ENV,
    )
    try:
        deadline = time.monotonic() + 60
        while not (root / "teacher8" / "metrics.csv").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert first.poll() is None, "the first run ended before the second started"
        second = subprocess.run(
            [*command, "--out", str(root)], capture_output=True, text=True, env=ENV, timeout=60
        )
        assert second.returncode == 2, second.stderr[-2000:]
        assert second.stderr.count("\n") == 1 and f"process {first.pid}" in second.stderr
        assert first.poll() is None  # the first is still at work, untouched
    finally:
        first.kill()
        first.wait()


@pytest.mark.slow
def test_two_teacher_commands_on_one_directory_only_the_first_writes(tmp_path: Path) -> None:
    # the two `teacher --formation 4 --out same` with a small budget
    out = tmp_path / "same"
    command = [sys.executable, "-m", "iamappo.cli", "teacher", "--formation", "4"]
    command += ["--out", str(out), *TINY, "mappo.total_env_steps=16000"]
    first = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV)
    deadline = time.monotonic() + 60
    while not (out / "metrics.csv").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    second = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=120)
    assert first.wait(timeout=300) == 0, first.communicate()[1][-2000:]
    assert second.returncode == 2 and f"process {first.pid}" in second.stderr
    rows = (out / "metrics.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in rows] == ["step", *map(str, range(1, 16000 // 32 + 1))]
    teacher.load(out)
