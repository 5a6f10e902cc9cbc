"""The reproduce pipeline: every stage, cached by its key, resumable."""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch
from PIL import Image
from test_locks import elsewhere, held_elsewhere

from iamappo.cli import main
from iamappo.common.artifact import RECORD, WEIGHTS, read_artifact
from iamappo.common.errors import CheckpointError, ConfigError, LockError, TrainingError
from iamappo.common.lock import LOCK
from iamappo.evaluation.aggregate import Cell, aggregate_cell
from iamappo.evaluation.evaluate import evaluate_methods, read_metrics, write
from iamappo.evaluation.methods import METHODS, Artifacts
from iamappo.evaluation.report import READS, report_config, write_report
from iamappo.evaluation.shipped import export_policies
from iamappo.pipeline import reproduce
from iamappo.pipeline.presets import (
    PRESETS,
    SELECT_IL,
    SHARED_CORES,
    STAGES,
    UPSTREAM,
    alone,
    stage_threads,
    upstream_of,
    usable_cpus,
)
from iamappo.pipeline.processes import stage_context
from iamappo.pipeline.reproduce import MARKER, Pipeline
from iamappo.stages import finetune, teacher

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
        "fig4c_r_at_parts.png",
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
    assert list(doc["methods"]) == list(METHODS)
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


def test_current_says_which_stages_would_run_and_writes_nothing(
    smoke_run: Path, tmp_path: Path
) -> None:
    root = copy(smoke_run, tmp_path)
    before = {p: p.stat().st_mtime_ns for p in root.rglob("*")}
    assert [Pipeline(root, SMOKE, progress=False).current(n) for n in STAGES] == [True] * 8
    # judged against the upstream records as they are: imitate's own config changed
    changed = Pipeline(root, SMOKE.override({"imitate.lr": 2e-3}), progress=False)
    assert [n for n in STAGES if not changed.current(n)] == ["imitate"]
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*")} == before
    pipeline = Pipeline(root, SMOKE, progress=False)
    (root / SELECT_IL).mkdir()  # another preset's pick, which evaluate empties
    (root / SELECT_IL / RECORD).write_text("{}")
    assert not pipeline.current("evaluate") and pipeline.current("report")
    (root / SELECT_IL / RECORD).unlink()
    (root / SELECT_IL / LOCK).write_text("")  # emptied: its lock file is all that is left
    assert pipeline.current("evaluate")
    (root / "distill" / RECORD).unlink()  # no record: it runs, and so does what reads it
    assert not pipeline.current("distill") and not pipeline.current("imitate")
    with pytest.raises(ConfigError, match="finetune_ce2"):
        pipeline.current("finetune_ce2")  # not a stage of this preset


def record_starts(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The stages side-by-side runs start processes for, in the order they start them."""
    context, started = stage_context(), []

    class Recording:  # the stages' context, noting which stage each process is for
        def Queue(self) -> Any:
            return context.Queue()

        def Process(self, target: Any, args: tuple) -> Any:
            started.append(args[2])
            return context.Process(target=target, args=args)

    monkeypatch.setattr(reproduce, "stage_context", Recording)
    return started


def test_side_by_side_a_process_starts_for_each_stage_that_runs_and_no_other(
    smoke_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = copy(smoke_run, tmp_path)
    started = record_starts(monkeypatch)
    (root / "evaluate" / RECORD).unlink()  # evaluate runs, then report, which reads it
    pipeline = Pipeline(root, SMOKE, progress=False, jobs=2)
    pipeline.run()
    assert started == pipeline.ran == ["evaluate", "report"]
    assert read_artifact(root / "report").upstream["evaluate"] == (
        read_artifact(root / "evaluate").identity()
    )


@pytest.mark.skipif(
    "forkserver" not in multiprocessing.get_all_start_methods(), reason="no fork server here"
)
def test_a_stage_forked_from_the_server_makes_what_a_spawned_process_makes(
    tmp_path: Path,
) -> None:
    context = stage_context()
    assert context.get_start_method() == "forkserver"
    made = {}
    for start in (context, multiprocessing.get_context("spawn")):
        root, results = tmp_path / start.get_start_method(), start.Queue()
        args = (str(root), SMOKE, "teacher4", "cpu", 1, results)
        process = start.Process(target=reproduce._stage_process, args=args)
        process.start()
        assert results.get(timeout=300)[:3] == ("teacher4", True, None)
        process.join()
        made[start.get_start_method()] = (root / "teacher4" / WEIGHTS).read_bytes()
    assert made["forkserver"] == made["spawn"]


@pytest.mark.slow  # about 60 s: eight stage processes
def test_stages_side_by_side_make_the_run_that_one_by_one_would(
    smoke_run: Path, tmp_path: Path
) -> None:
    root = tmp_path / "side"
    side = Pipeline(root, SMOKE, progress=False, jobs=2)
    side.run()
    assert sorted(side.ran) == sorted(STAGES)
    for name in STAGES:  # the same configs and upstream links as the one-by-one run's
        mine, theirs = read_artifact(root / name), read_artifact(smoke_run / name)
        assert (mine.config, mine.env) == (theirs.config, theirs.env), name
        assert mine.upstream.keys() == theirs.upstream.keys(), name
    again = Pipeline(root, SMOKE, progress=False)  # and one by one, it is all cached
    again.run()
    assert again.ran == []
    assert elsewhere(root, *(root / name for name in STAGES)).returncode == 0


def test_a_stage_that_fails_side_by_side_stops_the_run_with_its_error(tmp_path: Path) -> None:
    root = tmp_path / "side"
    with (
        held_elsewhere(root / "teacher4") as other,
        pytest.raises(LockError, match=rf"in use by process {other.pid}\b"),
    ):
        Pipeline(root, SMOKE, progress=False, jobs=2).run()
    assert not (root / "distill").exists()  # nothing downstream of the failure started
    with pytest.raises(ConfigError, match="jobs=0"):
        Pipeline(root, SMOKE, progress=False, jobs=0)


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


def test_ia_fine_tuning_that_starts_from_at_waits_for_it_and_follows_its_changes(
    smoke_run: Path, tmp_path: Path
) -> None:
    root = copy(smoke_run, tmp_path)
    from_at = SMOKE.override({"finetune_il.from_at": "start"})
    assert from_at.graph["finetune_il"] == ("distill", "imitate", "finetune_ce")
    assert SMOKE.graph == UPSTREAM and from_at.stages == STAGES == SMOKE.stages
    # finetune_il now comes after every stage but evaluate and report: it has both CPUs
    assert alone("finetune_il", from_at.graph) and not alone("finetune_il")
    assert [stage_threads(n, 2, 2, from_at.graph) for n in STAGES] == [2, 2, 2, 1, 1, 2, 2, 2]
    assert from_at.eta_minutes(jobs=2) > SMOKE.eta_minutes(jobs=2)
    pipeline = Pipeline(root, from_at, progress=False, jobs=2)
    pipeline.run()
    assert pipeline.ran == ["finetune_il", "evaluate", "report"]
    record = read_artifact(root / "finetune_il")
    assert record.upstream["finetune_ce"] == read_artifact(root / "finetune_ce").identity()
    changed = from_at.override({"finetune_ce.w_at": 2.0})
    pipeline = Pipeline(root, changed, progress=False)
    pipeline.run()
    assert pipeline.ran == ["finetune_ce", "finetune_il", "evaluate", "report"]


def test_ia_fine_tuning_with_at_as_a_candidate_runs_beside_it_and_picks_after_both(
    smoke_run: Path, tmp_path: Path
) -> None:
    root = copy(smoke_run, tmp_path)
    candidate = SMOKE.override({"finetune_il.from_at": "candidate"})
    assert candidate.graph["finetune_il"] == UPSTREAM["finetune_il"]
    assert candidate.graph["select_il"] == ("distill", "imitate", "finetune_ce", "finetune_il")
    assert candidate.graph["evaluate"] == ("distill", "imitate", "finetune_ce", "select_il")
    assert candidate.stages == (*STAGES[:6], "select_il", *STAGES[6:])
    # the fine-tunings share the CPUs as the paper's; the pick (1 s in smoke) has both
    threads = [stage_threads(n, 2, 2, candidate.graph) for n in candidate.stages]
    assert threads == [2, 2, 2, 1, 1, 1, 2, 2, 2]
    assert candidate.eta_minutes(jobs=2) == pytest.approx(SMOKE.eta_minutes(jobs=2) + 1 / 60)
    pipeline = Pipeline(root, candidate, progress=False, jobs=2)
    pipeline.run()
    # IA's fine-tuning is the paper's, cached; only the pick and what reads it run
    assert pipeline.ran == ["select_il", "evaluate", "report"]
    picked = read_artifact(root / "select_il")
    trained = read_artifact(root / "finetune_il")
    assert picked.upstream["finetune_il"] == trained.identity()
    assert read_artifact(root / "evaluate").upstream["finetune_il"] == picked.identity()
    assert Artifacts.in_run(root).finetune_il == root / "select_il"
    again = Pipeline(root, candidate, progress=False)
    again.run()
    assert again.ran == []
    cell = aggregate_cell(Cell("candidate", {}, {0: root, 1: root}), reps=10)  # it counts
    assert cell["seeds"] == [0, 1] and cell["missing_seeds"] == []
    shipped = export_policies(root, tmp_path / "shipped")  # the pick ships as the run's IA
    assert Artifacts.in_run(shipped).finetune_il == shipped / "select_il"
    assert read_artifact(shipped / "select_il").identity() == picked.identity()
    kept = root / ("finetune_ce" if picked.info["at"]["kept"] else "finetune_il")
    assert picked.files[WEIGHTS] == read_artifact(kept).files[WEIGHTS]
    # a changed AT re-runs the pick, not IA's fine-tuning
    changed = candidate.override({"finetune_ce.w_at": 2.0})
    pipeline = Pipeline(root, changed, progress=False)
    pipeline.run()
    assert pipeline.ran == ["finetune_ce", "select_il", "evaluate", "report"]
    # back to the paper's preset: the pick is not its IA any more
    pipeline = Pipeline(root, SMOKE, progress=False)
    pipeline.run()
    assert pipeline.ran == ["finetune_ce", "evaluate", "report"]
    assert Artifacts.in_run(root).finetune_il == root / "finetune_il"
    export_policies(root, shipped)
    assert Artifacts.in_run(shipped).finetune_il == shipped / "finetune_il"
    assert read_artifact(root / "evaluate").upstream == {
        name: read_artifact(smoke_run / name).identity() for name in UPSTREAM["evaluate"]
    }


def test_a_record_from_before_a_config_field_existed_is_still_cached(
    smoke_run: Path, tmp_path: Path
) -> None:
    root = copy(smoke_run, tmp_path)
    record = root / "teacher8" / RECORD
    doc = json.loads(record.read_text())
    del doc["config"]["mappo"]["inputs"]  # as written before the field was added
    record.write_text(json.dumps(doc))
    again = Pipeline(root, SMOKE, progress=False)
    again.run()
    assert again.ran == []
    doc["config"]["mappo"]["inputs"] = "relative"  # a value other than the default is a change
    record.write_text(json.dumps(doc))
    again = Pipeline(root, SMOKE, progress=False)
    again.run()
    assert again.ran == ["teacher8"]  # retrained to the same files: nothing downstream moves


def test_the_report_is_bound_to_every_stage_whose_files_it_reads(smoke_run: Path) -> None:
    # it plots the training stages' logs (Fig. 4b from both fine-tunings): with IA keeping AT's
    # pi_s, IA's fine-tuning can change behind an evaluation that stays current
    report = read_artifact(smoke_run / "report")
    read = ("teacher4", "teacher8", "distill", "imitate", "finetune_ce", "finetune_il")
    assert set(report.upstream) == {*read, "evaluate"}
    for name in read:
        assert report.upstream[name] == read_artifact(smoke_run / name).identity(), name
    assert set(UPSTREAM["report"]) == set(READS)  # the pipeline waits for each
    candidate = SMOKE.override({"finetune_il.from_at": "candidate", "pick_episodes": 4})
    assert "finetune_il" in candidate.graph["report"]
    assert "finetune_il" not in candidate.graph["evaluate"]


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
    assert pipeline.ran == list(STAGES)  # the F8 teacher learns beside teacher4: it too
    rows = (root / "teacher4" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 15  # 2,400 env-steps of 160 each, none left from the first run


def test_the_eta_side_by_side_is_the_longest_chain_of_stages() -> None:
    # smoke: teacher4 2 s then teacher8 2, distill 2, imitate 1 then finetune_il 2, evaluate
    # 2, report 8; the stages that share the CPUs (imitate, finetune_il) are 1.2x slower on
    # one core
    assert SMOKE.eta_minutes() == pytest.approx(21 / 60)
    assert SMOKE.eta_minutes(jobs=2) == pytest.approx(((1 + 2) * 1.2 + 2 + 2 + 2 + 2 + 8) / 60)


def test_side_by_side_the_longest_chain_of_stages_starts_first() -> None:
    # a second AT run (1 s) shorter than IA's chain (imitate 1 s, then finetune_il 2): in
    # the stages' order it would take the slot imitate frees, and IA's fine-tuning wait
    two = SMOKE.override(
        {
            "finetune_il.from_at": "candidate",
            "finetune_ce2.mappo.total_env_steps": 400,
            "pick_episodes": 4,
        }
    )
    assert two.stages.index("finetune_ce2") < two.stages.index("finetune_il")
    assert two.launch_order == (
        *STAGES[:3],
        "imitate",
        "finetune_ce",
        "finetune_il",
        "finetune_ce2",
        "select_ce",
        "select_il",
        *STAGES[6:],
    )
    # two slots, 1.2x on one core: imitate 6-7.2 beside finetune_ce 6-8.4; finetune_il
    # 7.2-9.6; finetune_ce2 8.4-9.6; both picks 9.6-10.8; evaluate 2 and report 8 (in the
    # stages' order: finetune_ce2 7.2-8.4, finetune_il 8.4-10.8, select_il to 12, so 22 s)
    assert two.eta_minutes(jobs=2) == pytest.approx(20.8 / 60)
    longer = dataclasses.replace(two, seconds=two.seconds | {"finetune_ce2": 2.5})
    # the second AT run 2.5 s, longer than IA's 2: it starts first
    order = longer.launch_order
    assert order.index("finetune_ce2") < order.index("finetune_il")


def test_side_by_side_processes_start_in_the_launch_order(
    smoke_run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = copy(smoke_run, tmp_path)
    started = record_starts(monkeypatch)
    # finetune_il's chain (2 + 8 + 2 s) is the longest of the two ready at once with
    # imitate cached: it starts before finetune_ce, which comes first in the stages' order
    for name in ("finetune_ce", "finetune_il"):
        shutil.rmtree(root / name)
    longer = dataclasses.replace(SMOKE, seconds=SMOKE.seconds | {"finetune_il": 8})
    assert longer.launch_order.index("finetune_il") < longer.launch_order.index("finetune_ce")
    pipeline = Pipeline(root, longer, progress=False, jobs=2)
    pipeline.run()
    assert started[:2] == ["finetune_il", "finetune_ce"]


def test_a_stage_nothing_can_run_beside_takes_every_cpu() -> None:
    assert upstream_of("finetune_il") == {"teacher8", "teacher4", "distill", "imitate"}
    assert upstream_of("teacher8") == {"teacher4"} and upstream_of("teacher4") == set()
    alone_stages = {"teacher4", "teacher8", "distill", "evaluate", "report"}
    assert {name for name in STAGES if alone(name)} == alone_stages
    assert [stage_threads(name, 2, 2) for name in STAGES] == [2, 2, 2, 1, 1, 1, 2, 2]
    assert stage_threads("finetune_ce", 16, 3) == 5 and stage_threads("teacher8", 16, 3) == 16
    assert stage_threads("imitate", 1, 2) == 1


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this OS")
def test_the_cpus_a_run_sizes_its_threads_by_are_its_own_not_the_machines() -> None:
    # a process limited to one CPU (taskset, a container's CPU set) counts one
    code = (
        "import os; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))}); "
        "from iamappo.pipeline.presets import usable_cpus; print(usable_cpus())"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "1"
    assert usable_cpus() == len(os.sched_getaffinity(0))


def test_a_second_at_fine_tuning_runs_beside_the_others_and_both_picks_read_it(
    smoke_run: Path, tmp_path: Path
) -> None:
    root = copy(smoke_run, tmp_path)
    two = SMOKE.override(
        {
            "finetune_il.from_at": "candidate",
            "finetune_ce2.mappo.total_env_steps": 1600,
            "pick_episodes": 4,
        }
    )
    # the second AT run is the first's config with the override, seeded as every stage
    assert two.finetune_ce2 == SMOKE.finetune_ce.replace(mappo={"total_env_steps": 1600})
    assert two.with_seed(3).finetune_ce2.mappo.seed == 3
    at_runs = ("finetune_ce", "finetune_ce2")
    assert two.graph["finetune_ce2"] == ("distill",)
    assert two.graph["select_ce"] == ("distill", *at_runs)
    assert two.graph["select_il"] == ("distill", "imitate", *at_runs, "finetune_il")
    assert two.graph["evaluate"] == ("distill", "imitate", "select_ce", "select_il")
    assert two.stages == (*STAGES[:5], "finetune_ce2", "select_ce", "finetune_il", "select_il",
                          *STAGES[6:])  # fmt: skip
    # on two slots (smoke's seconds; finetune_ce2 twice finetune_ce's budget, so 4 s; the
    # picks 1 s, one thread each, 1.2x), the longest chain first: teachers and distill 6 s;
    # finetune_ce2 6-10.8 beside imitate 6-7.2, then finetune_ce 7.2-9.6 and finetune_il
    # 9.6-12; select_ce 10.8-12, select_il 12-13.2; evaluate 2 and report 8, alone
    assert two.launch_order[3:5] == ("finetune_ce2", "imitate")
    assert two.eta_minutes(jobs=2) == pytest.approx(23.2 / 60)
    # on three slots of two cores, three stages at 2/3 of their speed x SHARED_CORES: imitate
    # (1.2 s) beside both AT runs, which have 1.2 s left and 3.6 left when it ends; finetune_il
    # (2.4) beside them until finetune_ce ends; then finetune_il's last 1.2 s beside
    # finetune_ce2 at full speed, finetune_ce2's last 1.2 s alone; both picks 1.2
    shared = 2 / 3 * SHARED_CORES
    assert two.eta_minutes(jobs=3) == pytest.approx((6 + 2 * 1.2 / shared + 3 * 1.2 + 10) / 60)
    assert two.eta_minutes(jobs=1) == pytest.approx((SMOKE.eta_minutes() * 60 + 4 + 1 + 1) / 60)
    pipeline = Pipeline(root, two, progress=False)  # one at a time; test_sweep: side by side
    pipeline.run()
    assert pipeline.ran == ["finetune_ce2", "select_ce", "select_il", "evaluate", "report"]
    at, ia = read_artifact(root / "select_ce"), read_artifact(root / "select_il")
    assert set(at.info["scores"]) == set(at_runs)
    assert set(ia.info["scores"]) == {"finetune_il", *at_runs}
    for picked in (at, ia):
        kept = read_artifact(root / picked.info["picked"])
        assert picked.files[WEIGHTS] == kept.files[WEIGHTS]
        assert picked.config["episodes"] == 4
    assert (at.config["rule"], ia.config["rule"]) == ("ce", "il")
    held = Artifacts.in_run(root)
    assert (held.finetune_ce, held.finetune_il) == (root / "select_ce", root / "select_il")
    evaluated = read_artifact(root / "evaluate").upstream
    assert (evaluated["finetune_ce"], evaluated["finetune_il"]) == (at.identity(), ia.identity())
    cell = aggregate_cell(Cell("two", {}, {0: root, 1: root}), reps=10)  # it counts
    assert cell["seeds"] == [0, 1] and cell["missing_seeds"] == []
    shipped = export_policies(root, tmp_path / "shipped")  # both picks ship as AT and IA
    assert Artifacts.in_run(shipped).finetune_ce == shipped / "select_ce"
    again = Pipeline(root, two, progress=False)
    again.run()
    assert again.ran == []
    # other pick episodes re-run both picks, no fine-tuning; the evaluation only if a pick's
    # actor changed (a stage reads its upstream's files)
    pipeline = Pipeline(root, two.override({"pick_episodes": 5}), progress=False)
    pipeline.run()
    moved = [read_artifact(root / p).identity() for p in ("select_ce", "select_il")]
    downstream = [] if moved == [at.identity(), ia.identity()] else ["evaluate", "report"]
    assert pipeline.ran == ["select_ce", "select_il", *downstream]
    # without the second run: select_il picks between IA's run and AT's on the same episodes
    one = two.override({"finetune_ce2": None})
    assert one.graph["select_il"] == ("distill", "imitate", "finetune_ce", "finetune_il")
    evaluated = read_artifact(root / "evaluate").upstream
    pipeline = Pipeline(root, one, progress=False)
    pipeline.run()
    # the evaluation runs again only if what it reads changed: AT is finetune_ce's now
    now = {"finetune_ce": "finetune_ce", "finetune_il": "select_il"}
    moved = any(read_artifact(root / d).identity() != evaluated[f] for f, d in now.items())
    assert pipeline.ran == ["select_il", *(["evaluate", "report"] if moved else [])]
    assert not (root / "select_ce").exists() or not (root / "select_ce" / RECORD).exists()
    assert Artifacts.in_run(root).finetune_ce == root / "finetune_ce"
    assert set(read_artifact(root / "select_il").info["scores"]) == {"finetune_il", "finetune_ce"}
    export_policies(root, shipped)
    assert Artifacts.in_run(shipped).finetune_ce == shipped / "finetune_ce"


def test_a_second_at_fine_tuning_and_the_picks_refuse_what_cannot_run() -> None:
    with pytest.raises(ConfigError, match="finetune_ce2 needs pick_episodes > 0"):
        SMOKE.override({"finetune_ce2.mappo.total_env_steps": 1600})
    with pytest.raises(ConfigError, match="pick_episodes=4: only stages select_ce and select_il"):
        SMOKE.override({"pick_episodes": 4})
    with pytest.raises(ConfigError, match="from_at=start starts IA from AT's pi_s"):
        SMOKE.override(
            {
                "finetune_il.from_at": "start",
                "finetune_ce2.mappo.total_env_steps": 1600,
                "pick_episodes": 4,
            }
        )
    with pytest.raises(ConfigError, match=r"finetune_ce2\.rule='il'"):
        SMOKE.override({"finetune_ce2.rule": "il", "pick_episodes": 4})
    with pytest.raises(ConfigError, match="pick_episodes=-1"):
        dataclasses.replace(SMOKE, pick_episodes=-1)
    # a second AT run made by an override is finetune_ce's final config, in either order
    made = {"finetune_ce2.mappo.total_env_steps": 1600, "pick_episodes": 4}
    first = SMOKE.override({**made, "finetune_ce.w_at": 2.0}).finetune_ce2
    assert first == SMOKE.override({"finetune_ce.w_at": 2.0, **made}).finetune_ce2
    assert (first.w_at, first.mappo.total_env_steps) == (2.0, 1600)
    # the picks' episodes are those rescore_top selects on: not both
    with pytest.raises(ConfigError, match=r"finetune_il\.rescore_top=1: the picks score"):
        PRESETS["paper"].override({"finetune_il.rescore_top": 1})
    # a bare key reaches the second AT run too
    two = SMOKE.override({"finetune_ce2.mappo.total_env_steps": 1600, "pick_episodes": 4})
    assert two.override({"mappo.actor_lr": 1e-4}).finetune_ce2.mappo.actor_lr == 1e-4
    with pytest.raises(ConfigError, match="finetune_ce2"):
        two.override({"nonsense": 1})


def test_only_the_paper_preset_opens_points_and_lets_ia_keep_ats_pi_s() -> None:
    # measured over five seeds (docs/assumptions.md, "opening a point in fine-tuning", "IA's
    # fine-tuning and AT's pi_s", "replay memory B"): adopted together for the paper preset,
    # not at the quick budget
    paper, quick = PRESETS["paper"], PRESETS["quick"]
    # both charge the steps near the area's edge (docs/assumptions.md, "an edge closer")
    assert paper.finetune_il.reward == "R+R_at+shape+edge" and paper.finetune_il.mappo.actor_id
    assert paper.finetune_ce.edge_margin == 1
    assert paper.finetune_il.replace(rule="ce", from_at="no") == paper.finetune_ce
    assert paper.finetune_il.from_at == "candidate" and paper.distill.collect == "central"
    assert "select_il" in paper.stages and "select_il" not in quick.stages
    # the picks on 1,024 episodes, and a second AT fine-tuning: finetune_ce's at lr 1e-3 and
    # 1M env-steps, so that a seed stays within the paper's 30 minutes on two cores
    # (docs/assumptions.md, "a second AT fine-tuning"); neither at the quick budget
    second = paper.finetune_ce.replace(mappo={"actor_lr": 1e-3, "total_env_steps": 1_000_000})
    assert (paper.finetune_ce2, paper.pick_episodes) == (second, 1024)
    assert "select_ce" in paper.stages and paper.eta_minutes(jobs=2) <= 30
    assert (quick.finetune_ce2, quick.pick_episodes) == (None, 0)
    for config in (quick.finetune_ce, quick.finetune_il):
        assert (config.reward, config.mappo.actor_id, config.from_at) == ("R+R_at", False, "no")
    assert quick.distill.collect == "fixed"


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


# ---- locks, and stages written behind the cache's back ----
def files(root: Path) -> dict[Path, bytes]:
    """Every file under ``root`` and its bytes, but the lock files (which name their holder)."""
    return {p: p.read_bytes() for p in root.rglob("*") if p.is_file() and p.name != LOCK}


def test_a_run_marks_its_root_and_gives_every_lock_back(smoke_run: Path) -> None:
    assert json.loads((smoke_run / MARKER).read_text())["preset"] == "smoke"
    stages = [smoke_run / name for name in STAGES]
    assert elsewhere(smoke_run, *stages).returncode == 0  # run() returned: nothing is held


def test_reading_a_run_takes_no_lock_and_writing_it_is_refused(
    smoke_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    stages = [smoke_run / name for name in STAGES]
    before = files(smoke_run)
    with held_elsewhere(smoke_run, *stages) as other:  # a reproduce run at work on it
        argv = ["evaluate", "--run", str(smoke_run), "--methods", "CE", "--episodes", "2"]
        assert main([*argv, "--out", str(tmp_path / "ev")]) == 0
        gif = tmp_path / "ce.gif"
        assert main(["render", "--run", str(smoke_run), "--method", "CE", "--out", str(gif)]) == 0
        png = tmp_path / "curves.png"
        assert main(["plot", str(smoke_run / "teacher8"), "--out", str(png)]) == 0
        teacher.load(smoke_run / "teacher8")
        finetune.load(smoke_run / "finetune_il", smoke_run / "distill", smoke_run / "imitate")
        says = rf"in use by process {other.pid}\b"
        result = evaluate_methods(Artifacts.in_run(smoke_run), ["CE"], episodes=2, seed=0)
        with pytest.raises(LockError, match=says):
            write(result, smoke_run / "evaluate")
        with pytest.raises(LockError, match=says):
            write_report(smoke_run, smoke_run / "report", report_config("smoke", 0))
        with pytest.raises(LockError, match=says):
            Pipeline(smoke_run, SMOKE, progress=False).run()
    capsys.readouterr()
    assert files(smoke_run) == before


def test_a_finished_stage_is_not_restarted_by_a_resume_without_checkpoints(
    smoke_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = Path(shutil.copytree(smoke_run / "teacher4", tmp_path / "teacher4"))  # no run around it
    shutil.rmtree(out / "checkpoints")
    before = {p.name: p.read_bytes() for p in (out / RECORD, out / WEIGHTS, out / "metrics.csv")}
    with pytest.raises(TrainingError, match=r"holds a finished teacher.*delete it or choose"):
        teacher.train(SMOKE.teacher4, out, resume=True, progress=False)
    tiny = ["mappo.total_env_steps=40", "mappo.num_envs=4", "mappo.rollout_steps=5"]
    argv = ["teacher", "--formation", "4", "--out", str(out), "--resume", *tiny]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds a finished teacher" in err, err
    assert {p.name: p.read_bytes() for p in (out / RECORD, out / WEIGHTS, out / "metrics.csv")} == (
        before
    )


def test_the_stage_commands_refuse_a_stage_of_a_reproduce_run(
    smoke_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the issue's `teacher --out runs/X/teacher8` (its checkpoints/ removed) and
    # `evaluate --run R --methods CE --episodes 4 --out R/evaluate`
    root = copy(smoke_run, tmp_path)
    shutil.rmtree(root / "teacher8" / "checkpoints")
    before = files(root)
    tiny = ["mappo.total_env_steps=40", "mappo.num_envs=4", "mappo.rollout_steps=5"]
    teachers = [str(root / "teacher8"), str(root / "teacher4")]
    commands = [
        ["teacher", "--formation", "8", "--out", str(root / "teacher8"), "--resume", *tiny],
        ["teacher", "--formation", "4", "--out", str(root / "teacher4"), *tiny],
        ["evaluate", "--run", str(root), "--methods", "CE", "--episodes", "4",
         "--out", str(root / "evaluate")],
        ["distill", "--teachers", *teachers, "--out", str(root / "distill"), "--episodes", "0",
         "epochs=1"],
        ["imitate", "--distill", str(root / "distill"), "--out", str(root / "imitate"),
         "--episodes", "0", "epochs=1"],
        ["finetune", "--rule", "ce", "--distill", str(root / "distill"),
         "--out", str(root / "finetune_ce"), *tiny],
        ["teacher", "--formation", "8", "--out", str(root), *tiny],  # the run's root itself
    ]  # fmt: skip
    for argv in commands:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1, err
        assert f"reproduce run {root}" in err and "(preset smoke)" in err, err
        assert f"`iamappo reproduce --preset smoke --out {root}`" in err, err
        assert "or another --out" in err, err
    assert files(root) == before
    pipeline = Pipeline(root, SMOKE, progress=False)
    pipeline.run()
    assert pipeline.ran == []  # the finished stages are the pipeline's own, untouched
    out = tmp_path / "elsewhere"  # any other --out is the user's
    argv = ["evaluate", "--run", str(root), "--methods", "CE", "--episodes", "4"]
    assert main([*argv, "--out", str(out)]) == 0


def test_an_evaluation_written_behind_the_cache_is_run_again(
    smoke_run: Path, tmp_path: Path
) -> None:
    # what `evaluate --out R/evaluate` did before the CLI refused it, through the library
    root = copy(smoke_run, tmp_path)
    result = evaluate_methods(Artifacts.in_run(root), ["CE"], episodes=4, seed=SMOKE.eval_seed)
    write(result, root / "evaluate")
    pipeline = Pipeline(root, SMOKE, progress=False)
    pipeline.run()
    assert pipeline.ran == ["evaluate", "report"]  # its record binds 4 CE episodes: not ours
    doc = read_metrics(root / "evaluate")
    assert list(doc["methods"]) == list(read_metrics(smoke_run / "evaluate")["methods"])
    assert doc["episodes"] == SMOKE.episodes
    report = (root / "report" / "report.md").read_text()
    assert f"{SMOKE.episodes} evaluation episodes per method" in report
    assert report == (smoke_run / "report" / "report.md").read_text()


def test_a_teacher_written_behind_the_cache_is_run_again(smoke_run: Path, tmp_path: Path) -> None:
    # what `teacher --out R/teacher8` did before the CLI refused it, through the library
    root = copy(smoke_run, tmp_path)
    shutil.rmtree(root / "teacher8")
    other = SMOKE.teacher8.replace(mappo={"seed": 5})
    teacher.train(other, root / "teacher8", progress=False, partners=[root / "teacher4"])
    assert read_artifact(root / "teacher8").files != read_artifact(smoke_run / "teacher8").files
    pipeline = Pipeline(root, SMOKE, progress=False)
    pipeline.run()
    assert pipeline.ran == ["teacher8"]  # its record binds another config: not the run's
    # trained again, it is the run's teacher once more, so what was built on it still holds
    assert read_artifact(root / "teacher8").files == read_artifact(smoke_run / "teacher8").files
