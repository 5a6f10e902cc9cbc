"""Seeds on Ray: the smoke preset over two seeds, resumed, on a started cluster, and killed."""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

pytest.importorskip("ray")
pytest.importorskip("rliable")

from iamappo.cli import main
from iamappo.common.artifact import RECORD, WEIGHTS, read_artifact
from iamappo.common.errors import ConfigError
from iamappo.pipeline.presets import STAGES, preset
from iamappo.pipeline.reproduce import reproduce
from iamappo.pipeline.sweep import _schedule, grid_cells, parse_seeds, sweep

TRAINED = [s for s in STAGES if s not in ("evaluate", "report")]
REPS = 300  # bootstrap replications of each sweep's aggregate (5000 by default; its own tests)


def weights(run: Path) -> dict[str, str]:
    return {s: read_artifact(run / s).files[WEIGHTS] for s in TRAINED}


def ray_processes() -> set[int]:
    """PIDs of Ray's servers on this machine (another sweep's may be running: compare sets)."""
    out = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
    rows = [line.split(None, 1) for line in out.splitlines()[1:]]
    return {int(pid) for pid, args in rows if "raylet" in args or "gcs_server" in args}


BEFORE = ray_processes()  # sound under pytest-xdist: --dist loadfile, and no other file starts Ray


@pytest.fixture(scope="module")
def smoke_sweep(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("sweep") / "s"
    result = sweep(root, "smoke", [0, 1], cpus_per_trial=1, progress=False, reps=REPS)
    return root, result


def test_parse_seeds_and_grids() -> None:
    assert parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert parse_seeds("3,0-1") == [3, 0, 1]
    for bad in ("", "a", "2-x", "1,1", "-1"):
        with pytest.raises(ConfigError, match="--seeds"):
            parse_seeds(bad)
    (default,) = grid_cells([])
    assert default.name == "default" and default.dir == "." and default.overrides == {}
    cells = grid_cells(["mappo.actor_lr=3e-4,1e-3", "distill.epochs=2,3"])
    assert len(cells) == 4
    assert cells[0].overrides == {"mappo.actor_lr": 3e-4, "distill.epochs": 2}
    assert cells[3].name == "mappo.actor_lr=1e-3,distill.epochs=3"
    with pytest.raises(ConfigError, match="--grid"):
        grid_cells(["mappo.actor_lr"])


class OrderedRay:
    """Ray's three calls that the scheduler uses, finishing tasks in the order they were
    submitted, with a log of ("submit" | "done", seed, stage) and each task's dependencies."""

    def __init__(self) -> None:
        self.log: list[tuple[str, int, str]] = []
        self.tasks: dict[int, tuple[int, str]] = {}
        self.deps: dict[tuple[int, str], set[tuple[int, str]]] = {}

    def remote(self, **_: object):
        def wrap(_fn):
            fake = self

            class Task:
                @staticmethod
                def remote(run: str, _preset, stage: str, _device, *deps: int) -> int:
                    seed = int(Path(run).name.removeprefix("seed-"))
                    ref = len(fake.tasks)
                    fake.tasks[ref] = (seed, stage)
                    fake.deps[seed, stage] = {fake.tasks[d] for d in deps}
                    fake.log.append(("submit", seed, stage))
                    return ref

            return Task

        return wrap

    def wait(self, refs: list[int], num_returns: int) -> tuple[list[int], list[int]]:
        first = min(refs)
        return [first], [r for r in refs if r != first]

    def get(self, ref: int) -> bool:
        self.log.append(("done", *self.tasks[ref]))
        return True


@pytest.mark.parametrize("window", [1, 2])
def test_the_sweep_keeps_at_most_window_pipelines_in_flight_in_seed_order(
    window: int, tmp_path: Path
) -> None:
    fake = OrderedRay()
    cells = grid_cells(())
    plans = {cells[0].name: preset("smoke")}
    ran, failures = _schedule(fake, tmp_path, plans, cells, [0, 1, 2], 1, False, "cpu", window)
    assert failures == [] and len(ran) == 3 * len(STAGES)
    started = [seed for kind, seed, stage in fake.log if kind == "submit" and stage == STAGES[0]]
    assert started == [0, 1, 2]
    for seed in range(window, 3):  # a seed starts only once an earlier one has finished
        start = fake.log.index(("submit", seed, STAGES[0]))
        finished = {
            s for kind, s, stage in fake.log[:start] if kind == "done" and stage == "report"
        }
        assert len(finished) == seed - window + 1


def test_ia_keeping_ats_pi_s_is_a_stage_after_both_fine_tunings(tmp_path: Path) -> None:
    fake = OrderedRay()
    cells = grid_cells(())
    plans = {cells[0].name: preset("smoke").override({"finetune_il.from_at": "candidate"})}
    ran, failures = _schedule(fake, tmp_path, plans, cells, [0, 1], 1, False, "cpu", 2)
    submitted = [stage for kind, seed, stage in fake.log if kind == "submit" and seed == 0]
    assert failures == [] and len(ran) == 2 * len(submitted)
    assert submitted == [*STAGES[:6], "select_il", *STAGES[6:]]
    for seed in (0, 1):  # Ray starts a task once the tasks it is given have finished
        both = {(seed, "finetune_ce"), (seed, "finetune_il")}
        assert both <= fake.deps[seed, "select_il"] and not both & fake.deps[seed, "finetune_il"]
        assert (seed, "select_il") in fake.deps[seed, "evaluate"]
        assert (seed, "finetune_il") not in fake.deps[seed, "evaluate"]


def test_a_second_at_fine_tuning_is_a_task_beside_the_first_and_its_pick_after_both(
    tmp_path: Path,
) -> None:
    fake = OrderedRay()
    cells = grid_cells(())
    two = {"finetune_ce2.mappo.total_env_steps": 1600, "pick_episodes": 4}
    plans = {cells[0].name: preset("smoke").override(two)}
    ran, failures = _schedule(fake, tmp_path, plans, cells, [0], 1, False, "cpu", 1)
    submitted = [stage for kind, seed, stage in fake.log if kind == "submit"]
    assert failures == [] and len(ran) == len(submitted)
    assert submitted == [*STAGES[:5], "finetune_ce2", "select_ce", *STAGES[5:]]
    at_runs = {(0, "finetune_ce"), (0, "finetune_ce2")}
    assert not at_runs & fake.deps[0, "finetune_ce2"]
    assert at_runs <= fake.deps[0, "select_ce"]
    assert (0, "select_ce") in fake.deps[0, "evaluate"]
    assert (0, "finetune_ce") not in fake.deps[0, "evaluate"]


class OneSeedRay(OrderedRay):
    """:class:`OrderedRay` with the calls :func:`sweep` makes around the scheduler."""

    def init(self, **_: object) -> None:
        pass

    def nodes(self) -> list[dict]:
        return [{"Alive": True, "Resources": {"CPU": 2.0}}]

    def shutdown(self) -> None:
        pass


def test_a_sweep_of_one_seed_runs_it_and_aggregates_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.setattr("iamappo.pipeline.sweep._ray", OneSeedRay)
    result = sweep(tmp_path / "one", "smoke", [0], progress=False, reps=REPS)
    assert result.failures == [] and len(result.ran) == len(STAGES)
    assert result.aggregate is None and not (tmp_path / "one" / "aggregate").exists()
    args = ["sweep", "--preset", "smoke", "--seeds", "0", "--out", str(tmp_path / "cli")]
    assert main(args) == 0
    assert "one seed: no aggregate" in capsys.readouterr().out


def test_a_sweep_runs_every_stage_of_every_seed_and_aggregates(smoke_sweep) -> None:
    root, result = smoke_sweep
    assert result.failures == []
    assert sorted(result.ran) == sorted(("default", s, stage) for s in (0, 1) for stage in STAGES)
    for seed in (0, 1):
        for stage in STAGES:
            read_artifact(root / f"seed-{seed}" / stage)  # every file sha256-checked
    doc = json.loads((result.aggregate / "aggregate.json").read_text())
    assert doc["cells"]["default"]["seeds"] == [0, 1]
    assert (result.aggregate / "aggregate.md").read_text().startswith("# Results over seeds")
    spec = json.loads((root / "sweep.json").read_text())
    assert spec["preset"] == "smoke" and spec["seeds"] == [0, 1]
    assert ray_processes() <= BEFORE  # the local Ray it started is gone


def test_a_sweep_stage_is_the_reproduce_stage(smoke_sweep, tmp_path: Path) -> None:
    """Each Ray task runs on the CPU Ray gave it (one thread), so a one-thread reproduce of the
    same seed gives the same weights."""
    root, _ = smoke_sweep
    torch.set_num_threads(1)
    reproduce(tmp_path / "one", "smoke", seed=1, progress=False)
    assert weights(root / "seed-1") == weights(tmp_path / "one")
    assert weights(root / "seed-0") != weights(root / "seed-1")


def test_a_second_sweep_reruns_nothing(smoke_sweep) -> None:
    root, _ = smoke_sweep
    again = sweep(root, "smoke", [0, 1], cpus_per_trial=1, progress=False, reps=REPS)
    assert again.ran == [] and again.failures == []
    with pytest.raises(ConfigError, match="holds another sweep"):
        sweep(root, "smoke", [0, 1, 2], progress=False, reps=REPS)


def test_a_stage_current_with_all_its_upstream_is_no_task(smoke_sweep, tmp_path: Path) -> None:
    root = Path(shutil.copytree(smoke_sweep[0], tmp_path / "s"))
    cells, fake = grid_cells(()), OrderedRay()
    plans = {cells[0].name: preset("smoke")}
    ran, failures = _schedule(fake, root, plans, cells, [0, 1], 1, False, "cpu", 2)
    assert fake.log == [] and ran == [] and failures == []  # a finished sweep: no task at all
    (root / "seed-1" / "finetune_il" / RECORD).unlink()  # finetune_il runs, and what reads it
    ran, failures = _schedule(fake, root, plans, cells, [0, 1], 1, False, "cpu", 2)
    submitted = [(seed, stage) for kind, seed, stage in fake.log if kind == "submit"]
    assert submitted == [(1, "finetune_il"), (1, "evaluate"), (1, "report")]
    assert fake.deps[1, "finetune_il"] == set()
    assert fake.deps[1, "report"] == {(1, "finetune_il"), (1, "evaluate")}
    assert fake.deps[1, "evaluate"] == {(1, "finetune_il")} and failures == []


@pytest.mark.slow
def test_a_failing_stage_is_reported_while_the_other_seeds_finish(
    smoke_sweep, tmp_path: Path
) -> None:
    root, _ = smoke_sweep
    broken = tmp_path / "b"
    shutil.copytree(root, broken)
    shutil.rmtree(broken / "seed-1" / "imitate")
    (broken / "seed-1" / "imitate").write_text("not a directory")  # seed 1's imitate fails
    result = sweep(broken, "smoke", [0, 1], cpus_per_trial=1, progress=False, reps=REPS)
    failed = {f.stage: f.error for f in result.failures}
    assert {f.seed for f in result.failures} == {1}
    assert set(failed) == {"imitate", "finetune_il", "evaluate", "report"}
    assert "imitate" in failed["imitate"] or "directory" in failed["imitate"].lower()
    assert failed["finetune_il"] == "skipped: upstream imitate failed"
    assert read_artifact(broken / "seed-1" / "finetune_ce").stage == "finetune"  # not downstream
    assert result.aggregate is None  # one seed finished: nothing to aggregate over


@pytest.mark.slow
def test_the_same_sweep_on_a_started_cluster(tmp_path: Path) -> None:
    """``ray start --head --block`` in its own session, so that stopping it stops exactly this
    cluster (``ray stop`` would stop every Ray on the machine)."""
    port = 6390 + os.getpid() % 500
    temp = Path("/tmp") / f"ray-{os.getpid()}"  # a unix socket path must stay short
    start = [sys.executable, "-m", "ray.scripts.scripts", "start", "--head", "--block"]
    start += [f"--port={port}", "--num-cpus=2"]
    start += ["--include-dashboard=false", f"--temp-dir={temp}"]
    token = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    env = {**os.environ, "RAY_ADDRESS": "", **token}  # head and driver share the cluster's token
    log = tmp_path / "head.log"
    with log.open("w") as out:
        head = subprocess.Popen(start, env=env, start_new_session=True, stdout=out, stderr=out)
    try:
        deadline = time.time() + 90
        while "Ray runtime started" not in log.read_text() and time.time() < deadline:
            time.sleep(0.5)
        address = re.search(r"ray start --address='([^']+)'", log.read_text())[1]
        command = [sys.executable, "-m", "iamappo", "sweep", "--preset", "smoke"]
        command += ["--seeds", "0-1", "--address", address, "--out", str(tmp_path / "c")]
        command += ["--reps", str(REPS)]
        done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
        assert f"{2 * len(STAGES)} stage(s) ran" in done.stdout
        for seed in (0, 1):
            for stage in STAGES:
                read_artifact(tmp_path / "c" / f"seed-{seed}" / stage)
    finally:
        os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
        shutil.rmtree(temp, ignore_errors=True)
    time.sleep(2)
    assert ray_processes() <= BEFORE


@pytest.mark.slow
def test_a_killed_sweep_resumes_to_the_same_artifacts(smoke_sweep, tmp_path: Path) -> None:
    root, _ = smoke_sweep
    out = tmp_path / "k"
    code = (
        "from iamappo.pipeline.sweep import sweep; "
        f"sweep({str(out)!r}, 'smoke', [0, 1], cpus_per_trial=1, progress=False, reps={REPS})"
    )
    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.time() + 120
    while not list(out.glob("seed-*/distill/checkpoints")) and time.time() < deadline:
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)  # mid-stage
    proc.wait(timeout=60)
    time.sleep(2)
    assert ray_processes() <= BEFORE
    result = sweep(out, "smoke", [0, 1], cpus_per_trial=1, progress=False, reps=REPS)
    assert result.failures == [] and result.ran  # what was cut short ran again
    for seed in (0, 1):
        assert weights(out / f"seed-{seed}") == weights(root / f"seed-{seed}")
