"""Evaluation of the six methods on common episodes, its files and schema, and method GIFs."""

from __future__ import annotations

import concurrent.futures
import csv
import json
import math
import os
import re
import sys
import time
from pathlib import Path

import pytest
import torch
from PIL import Image
from stage_records import write_stages

from iamappo.common.artifact import RECORD, read_artifact
from iamappo.common.errors import CheckpointError, ConfigError
from iamappo.common.files import sha256_file
from iamappo.common.lock import LOCK
from iamappo.common.networks import GaussianActor
from iamappo.common.stats import mean_ci95
from iamappo.env.config import FMAConfig
from iamappo.evaluation import evaluate
from iamappo.evaluation.demo import pick_episode
from iamappo.evaluation.evaluate import (
    FILES,
    METRIC_FIELDS,
    TEXT_FIELDS,
    MethodResult,
    evaluate_methods,
    read_metrics,
    validate_metrics,
    write,
)
from iamappo.evaluation.methods import METHODS, Artifacts
from iamappo.evaluation.render import render_method
from iamappo.evaluation.report import communication_markdown
from iamappo.hierarchy import comm
from iamappo.hierarchy.rollout import rollout
from iamappo.hierarchy.rules import DivisionPolicy, division_feature_dim
from iamappo.pipeline.processes import worker_context

ENV = FMAConfig(episode_length=10)
E = 8
DOCS = Path(__file__).resolve().parents[1] / "docs" / "evaluation.md"

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory: pytest.TempPathFactory) -> Artifacts:
    """A tiny student, a pi_f imitated under it, and 'fine-tuned' copies of the student itself,
    so CE and AT (and IL and IA) act with the same policy under the same rule."""
    root = tmp_path_factory.mktemp("artifacts")
    torch.manual_seed(0)
    actor = GaussianActor(ENV.team_obs_dim, 2, (16, 16), init_log_std=-0.5)
    pi_f = DivisionPolicy(
        division_feature_dim(ENV.num_agents, ENV.num_formations), ENV.num_formations, (16,)
    )
    return write_stages(root, ENV, actor, pi_f)


@pytest.fixture(scope="module")
def evaluated(artifacts: Artifacts):
    """All six methods on E episodes, and each method's episode recorded whole."""
    recorded = []

    def recording_rollout(env, policy, rule, seed=None, record=False):
        episode = rollout(env, policy, rule, seed=seed, record=True)
        recorded.append(episode)
        return episode

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(evaluate, "rollout", recording_rollout)
        result = evaluate_methods(artifacts, episodes=E, seed=7)
    return result, dict(zip(result.methods, recorded, strict=True))


def test_every_method_starts_from_the_same_states(evaluated) -> None:
    result, episodes = evaluated
    assert list(result.methods) == list(METHODS)
    first = episodes["RAN"].states[0]
    for name, episode in episodes.items():
        start = episode.states[0]
        for field in ("p", "v", "p_e", "v_e", "pattern"):
            assert torch.equal(getattr(start, field), getattr(first, field)), (name, field)
    assert not torch.equal(first.p[0], first.p[1])  # E different episodes, not one repeated


@pytest.mark.parametrize("a, b", [("CE", "AT"), ("IL", "IA")])
def test_same_rule_and_policy_give_identical_episodes(evaluated, a: str, b: str) -> None:
    result, _ = evaluated
    ra, rb = result.methods[a], result.methods[b]
    assert torch.equal(ra.returns, rb.returns)
    assert torch.equal(ra.events, rb.events)
    assert torch.equal(ra.communication.down, rb.communication.down)


def test_a_method_alone_gives_what_it_gave_among_others(artifacts: Artifacts, evaluated) -> None:
    result, _ = evaluated
    alone = evaluate_methods(artifacts, ["ce"], episodes=E, seed=7).methods["CE"]
    assert torch.equal(alone.returns, result.methods["CE"].returns)
    assert torch.equal(alone.events, result.methods["CE"].events)


def test_methods_in_worker_processes_give_the_same_numbers_to_the_bit(
    artifacts: Artifacts,
) -> None:
    """Sampled actions too: each method draws only from its own env's generator, so which
    process measures it, and after which other method, changes nothing."""
    names = ["RAN", "IL", "IA", "Scripted-CE"]
    here = evaluate_methods(artifacts, names, episodes=E, seed=7, actions="sampled")
    apart = evaluate_methods(
        artifacts,
        names,
        episodes=E,
        seed=7,
        actions="sampled",
        workers=2,
        mp_context=worker_context(),
    )
    assert list(apart.methods) == names
    for name in names:
        a, b = here.methods[name], apart.methods[name]
        for field in ("returns", "events", "shares", "groups"):
            assert torch.equal(getattr(a, field), getattr(b, field)), (name, field)
        assert torch.equal(a.communication.up, b.communication.up)
        assert torch.equal(a.communication.down, b.communication.down)
    assert json.dumps(_without_wall_time(here.to_dict())) == json.dumps(
        _without_wall_time(apart.to_dict())
    )


def _fail_naming_the_process(*args: object) -> None:
    raise ConfigError(f"measured in process {os.getpid()}")


@pytest.mark.parametrize("start", ["worker_context", "spawn"])
def test_workers_measure_in_other_processes_and_their_errors_reach_the_caller(
    artifacts: Artifacts, monkeypatch: pytest.MonkeyPatch, start: str
) -> None:
    """A forked worker sees the patched measurement; a spawned one (``mp_context=None``)
    imports the module afresh and measures for real, as the parent does."""
    if start == "spawn":
        names = ["CE", "Scripted-CE"]
        apart = evaluate_methods(artifacts, names, episodes=2, seed=7, workers=2)
        here = evaluate_methods(artifacts, names, episodes=2, seed=7)
        for name in names:
            assert torch.equal(apart.methods[name].returns, here.methods[name].returns)
        return
    monkeypatch.setattr(evaluate, "_measure_built", _fail_naming_the_process)
    with pytest.raises(ConfigError, match=r"measured in process \d+$") as raised:
        evaluate_methods(
            artifacts, ["CE", "AT", "IL"], episodes=2, workers=2, mp_context=worker_context()
        )
    assert int(str(raised.value).split()[-1]) != os.getpid()


def _sleep(seconds: float) -> None:
    time.sleep(seconds)


def _start_sleeping_workers() -> None:
    context = worker_context()
    with concurrent.futures.ProcessPoolExecutor(
        2, context, evaluate.init_worker, (os.getpid(),)
    ) as pool:
        list(pool.map(_sleep, [60, 60]))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux's")
def test_workers_end_with_the_process_that_started_them() -> None:
    """A stage process killed by the pipeline (SIGTERM) leaves no worker behind holding what it
    inherited, such as the stage's lock."""
    stage = worker_context().Process(target=_start_sleeping_workers)
    stage.start()
    children: list[str] = []
    for _ in range(100):
        children = Path(f"/proc/{stage.pid}/task/{stage.pid}/children").read_text().split()
        if len(children) == 2:
            break
        time.sleep(0.1)
    assert len(children) == 2
    stage.terminate()
    stage.join()
    deadline = time.monotonic() + 10
    while any(_alive(pid) for pid in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(pid) for pid in children)


def _alive(pid: str) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_workers_are_refused_where_they_cannot_run(artifacts: Artifacts) -> None:
    for bad in (0, 1.5, True):
        with pytest.raises(ConfigError, match="workers="):
            evaluate_methods(artifacts, ["CE"], episodes=E, workers=bad)
    with pytest.raises(ConfigError, match="workers are CPU processes"):
        evaluate_methods(artifacts, ["CE"], episodes=E, workers=2, device="cuda")


def _without_wall_time(doc: dict) -> dict:
    for row in doc["methods"].values():
        row.pop("wall_time_s")
    return doc


def test_ci95_on_a_hand_computed_case() -> None:
    mean, ci = mean_ci95(torch.tensor([1.0, 2.0, 3.0, 4.0]))
    # sample variance (2.25 + 0.25 + 0.25 + 2.25) / 3 = 5/3; CI = 1.96 * sqrt(5/3) / sqrt(4)
    assert mean == 2.5
    assert ci == pytest.approx(1.96 * math.sqrt(5 / 3) / 2, rel=1e-12)
    with pytest.raises(ValueError, match=">= 2 values"):
        mean_ci95(torch.tensor([1.0]))

    returns = torch.zeros(4, 5, dtype=torch.float64)
    returns[:, 0] = torch.tensor([-10.0, -20.0, -30.0, -40.0])
    zero = torch.zeros(4, dtype=torch.float64)
    returns[:, 4] = torch.tensor([-6.0, 0.0, -3.0, -3.0])  # R_at
    # per episode: R_f = 0 on these shares of its 10 steps, split on, mixed on, R_f = 0 with a
    # collapsed group on
    shares = torch.tensor(
        [[1.0, 0.3, 0.1, 0.5], [0.5, 0.0, 0.0, 0.5], [0.8, 0.2, 0.2, 0.0], [0.7, 0.1, 0.0, 0.2]]
    )
    # per episode: groups held over its 10 steps, their summed spread, how many collapsed
    groups = torch.tensor([[13.0, 6.5, 7.0], [10.0, 9.0, 1.0], [12.0, 0.0, 12.0], [10.0, 6.5, 0.0]])
    bits = comm.Bits(zero, zero)
    result = MethodResult(METHODS["CE"], returns, torch.zeros(4, 4), bits, 10, 0.5, shares, groups)
    m = result.metrics()
    assert (m["formation_ok"], m["split_share"], m["mixed_share"]) == pytest.approx(
        (0.75, 0.15, 0.075)
    )
    assert m["formation_ok_collapsed"] == pytest.approx(0.3)
    # pooled over the 45 group-steps, not averaged per episode
    assert (m["group_spread"], m["collapsed_share"]) == pytest.approx((22 / 45, 20 / 45))
    # 12 of R_at over 3 + 0 + 2 + 1 = 6 split steps
    assert m["R_at_per_split_step"] == pytest.approx(-12 / 6)
    assert m["R_at"] == pytest.approx(10 * m["split_share"] * m["R_at_per_split_step"])
    assert m["R_per_episode"] == -25.0
    assert m["R_per_episode_ci95"] == pytest.approx(10 * ci, rel=1e-12)
    assert m["R_per_step"] == -2.5
    assert m["R_per_step_ci95"] == pytest.approx(ci, rel=1e-12)


def test_communication_equals_the_papers_formulas(evaluated) -> None:
    result, episodes = evaluated
    t, n = ENV.episode_length, ENV.num_agents
    per_episode = {  # bits per step (up, down), section II-B
        "CE": (n * 64 + 64, n * 1),
        "RAN": (n * 64 + 64, n * 1),
        "LF": ((n - 1) * 64, (n - 1) * 1),
    }
    for name, (up, down) in per_episode.items():
        bits = result.methods[name].communication
        assert torch.equal(bits.up, torch.full((E,), float(up * t), dtype=torch.float64))
        assert torch.equal(bits.down, torch.full((E,), float(down * t), dtype=torch.float64))
        m = result.methods[name].metrics()
        assert m["comm_up_kB"] == pytest.approx(up * t / 8000, rel=1e-12)
        assert m["comm_overall_kB"] == pytest.approx((up + down) * t / 8000, rel=1e-12)
    assert result.methods["CE"].metrics()["comm_overall_kB"] == pytest.approx(0.73, rel=1e-12)
    # decentralised: sum over the T decision steps of sum_i |xi_i(t)| * (Omega_s + Omega_z)
    heard = torch.stack(episodes["IL"].neighbours[:-1]).sum((0, 2, 3)).to(torch.float64)
    assert torch.equal(result.methods["IL"].communication.down, heard * 4)
    assert result.methods["IL"].metrics()["comm_up_kB"] == 0.0
    table = communication_markdown(result.to_dict()["methods"])
    assert "| CE | 0.72 | 0.01 | 0.73 | CE/RAN-MAPPO | 11.70 | 1.44 | 13.14 |" in table
    assert "| IL | - |" in table


def test_files_round_trip_and_validate(artifacts: Artifacts, evaluated, tmp_path: Path) -> None:
    result, _ = evaluated
    paths = write(result, tmp_path / "eval")
    doc = json.loads(paths["json"].read_text())
    validate_metrics(doc)
    assert doc == json.loads(json.dumps(result.to_dict()))
    stages = {"distill": "distill", "imitate": "imitate"}
    stages |= {"finetune_ce": "finetune", "finetune_il": "finetune"}
    for field, stage in stages.items():
        identity = doc["artifacts"][field]
        assert identity == read_artifact(getattr(artifacts, field)).identity()
        assert identity["stage"] == stage and set(identity) == {"stage", "kind", "files"}
    assert FMAConfig.from_dict(doc["env"]) == ENV
    rows = list(csv.DictReader(paths["csv"].open()))
    assert [r["method"] for r in rows] == list(METHODS)
    assert list(rows[0]) == ["method", *TEXT_FIELDS, *METRIC_FIELDS]
    assert float(rows[1]["R_per_episode"]) == doc["methods"]["CE"]["R_per_episode"]
    table = [line for line in paths["md"].read_text().splitlines() if line.startswith("|")]
    assert len(table) == 2 + len(METHODS)
    assert [line.split(" | ")[0] for line in table[2:]] == [f"| {m}" for m in METHODS]
    assert not list((tmp_path / "eval").glob(".*tmp*"))


def test_sampled_actions_change_the_learned_methods_only_and_are_reproducible(
    artifacts: Artifacts, tmp_path: Path
) -> None:
    names = ["CE", "AT", "Scripted-CE"]
    mean = evaluate_methods(artifacts, names, episodes=4, seed=3)
    sampled = evaluate_methods(artifacts, names, episodes=4, seed=3, actions="sampled")
    again = evaluate_methods(artifacts, names, episodes=4, seed=3, actions="sampled")
    for name in ("CE", "AT"):  # a Gaussian sample is not the mean
        assert not torch.equal(mean.methods[name].returns, sampled.methods[name].returns), name
        assert torch.equal(sampled.methods[name].returns, again.methods[name].returns), name
    # the scripted controller has no Gaussian: the same episodes either way
    assert torch.equal(mean.methods["Scripted-CE"].returns, sampled.methods["Scripted-CE"].returns)
    write(sampled, tmp_path / "sampled")
    doc = read_metrics(tmp_path / "sampled")
    assert doc["actions"] == "sampled"
    assert read_artifact(tmp_path / "sampled").config["actions"] == "sampled"
    with pytest.raises(ValueError, match="actions='greedy'"):
        evaluate_methods(artifacts, ["CE"], episodes=2, seed=3, actions="greedy")


def test_write_records_the_files_and_what_was_evaluated(
    artifacts: Artifacts, evaluated, tmp_path: Path
) -> None:
    result, _ = evaluated
    out = tmp_path / "eval"
    write(result, out)
    got = read_artifact(out, stage="evaluate", kind="metrics")
    assert sorted(p.name for p in out.iterdir()) == sorted([*FILES, RECORD, LOCK])
    assert got.files == {name: sha256_file(out / name) for name in FILES}
    assert got.config == {"episodes": E, "seed": 7, "methods": list(METHODS), "actions": "mean"}
    assert got.upstream == {
        field: read_artifact(getattr(artifacts, field)).identity()
        for field in ("distill", "imitate", "finetune_ce", "finetune_il")
    }
    assert FMAConfig.from_dict(got.env) == ENV
    # another evaluation binds its own episodes, seed and methods, and only the artifacts given
    other = evaluate_methods(Artifacts(artifacts.distill), ["lf", "CE"], episodes=2, seed=3)
    write(other, tmp_path / "other")
    again = read_artifact(tmp_path / "other", stage="evaluate", kind="metrics")
    assert again.config == {"episodes": 2, "seed": 3, "methods": ["LF", "CE"], "actions": "mean"}
    assert again.upstream == {"distill": read_artifact(artifacts.distill).identity()}


def test_read_metrics_refuses_a_metrics_json_altered_after_writing(
    artifacts: Artifacts, evaluated, tmp_path: Path
) -> None:
    result, _ = evaluated
    out = tmp_path / "eval"
    write(result, out)
    assert read_metrics(out) == json.loads(json.dumps(result.to_dict()))
    doc = json.loads((out / "metrics.json").read_text())
    doc["methods"]["IA"]["R_per_episode"] += 1.0  # still valid under the schema
    validate_metrics(doc)
    (out / "metrics.json").write_text(json.dumps(doc, indent=2) + "\n")
    with pytest.raises(CheckpointError, match=r"metrics\.json is corrupt or from another run"):
        read_metrics(out)
    with pytest.raises(CheckpointError, match="holds a 'distill' artifact"):
        read_metrics(artifacts.distill)
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match=r"artifact\.json is missing"):
        read_metrics(tmp_path / "empty")


def _corrupt(doc: dict, path: str, value) -> dict:
    doc = json.loads(json.dumps(doc))
    *parents, last = path.split(".")
    node = doc
    for key in parents:
        node = node[key]
    if value is KeyError:
        del node[last]
    else:
        node[last] = value
    return doc


@pytest.mark.parametrize(
    "path, value, message",
    [
        ("seed", KeyError, "seed is missing"),
        ("schema", "other", "schema is 'other'"),
        ("version", 1, "version is 1"),
        ("actions", "greedy", "actions must be one of"),
        ("methods.CE.R_per_step", KeyError, "methods.CE.R_per_step is missing"),
        ("methods.IA.R_per_episode", math.nan, "methods.IA.R_per_episode is nan"),
        ("methods.LF.comm_down_kB", math.inf, "methods.LF.comm_down_kB is inf"),
        ("methods.CE.R_per_episode_ci95", -1.0, "methods.CE.R_per_episode_ci95 is -1.0"),
        ("methods.RAN.collisions", "3", "methods.RAN.collisions must be a number"),
        ("methods.CE.paper_row", None, "methods.CE.paper_row must be a string"),
        ("methods.IL.rule", KeyError, "methods.IL.rule is missing"),
        ("methods.AT.policy", 3, "methods.AT.policy must be a string"),
        ("artifacts.distill", None, "artifacts.distill must be an artifact identity"),
        ("artifacts.finetune_ce", KeyError, "artifacts.finetune_ce is missing"),
        ("artifacts.imitate.kind", 1, "artifacts.imitate.kind must be a string"),
        ("artifacts.finetune_il.files", None, "artifacts.finetune_il.files must be an object"),
        ("env.num_agents", 0, "env is not a valid FMAConfig"),
    ],
)
def test_a_corrupt_metrics_json_is_refused(evaluated, path: str, value, message: str) -> None:
    result, _ = evaluated
    doc = json.loads(json.dumps(result.to_dict()))
    validate_metrics(doc)
    with pytest.raises(ValueError, match=re.escape(message)):
        validate_metrics(_corrupt(doc, path, value))


def test_a_nan_read_back_from_disk_is_refused(evaluated, tmp_path: Path) -> None:
    result, _ = evaluated
    text = json.dumps(_corrupt(result.to_dict(), "methods.AT.R_f", math.nan))
    assert "NaN" in text
    with pytest.raises(ValueError, match=r"methods\.AT\.R_f is nan"):
        validate_metrics(json.loads(text))


def test_a_method_without_its_artifact_is_refused_or_skipped(artifacts: Artifacts) -> None:
    only_student = Artifacts(artifacts.distill)
    with pytest.raises(ConfigError, match="method IA needs the finetune_il artifact"):
        evaluate_methods(only_student, ["CE", "IA"], episodes=2)
    without_pi_f = Artifacts(artifacts.distill, finetune_il=artifacts.finetune_il)
    with pytest.raises(ConfigError, match="method IA needs the imitate artifact"):
        evaluate_methods(without_pi_f, ["IA"], episodes=2)
    result = evaluate_methods(only_student, ["CE", "IA"], episodes=2, skip_missing=True)
    assert list(result.methods) == ["CE"]
    assert "needs the finetune_il artifact" in result.skipped["IA"]
    assert result.to_dict()["artifacts"]["imitate"] is None
    validate_metrics(json.loads(json.dumps(result.to_dict())))
    with pytest.raises(ConfigError, match="no method could be evaluated"):
        evaluate_methods(only_student, ["AT"], episodes=2, skip_missing=True)
    with pytest.raises(ConfigError, match="expected one of"):
        evaluate_methods(only_student, ["XX"], episodes=2, skip_missing=True)
    with pytest.raises(ConfigError, match=">= 2 episodes"):
        evaluate_methods(only_student, ["CE"], episodes=1)


def test_pick_episode_prefers_the_re_united_swarm_that_is_well_formed_longest() -> None:
    f8, f4 = [8] * 8, [4] * 4 + [8] * 4
    pattern = torch.tensor(
        [
            [f8, f8, f8, f8],
            [f4, f4, f4, f8],
            [f8, f4, f8, f8],
            [f8, f8, f8, f8],
        ]
    )  # [T=4, B=4, N=8]: envs 0, 1, 2 split at t=1; 0 and 2 re-unite for 2 steps, 1 for 1
    formed = torch.tensor([[1, 0, 0, 0], [0, 0, 1, 1], [0, 1, 1, 1], [1, 1, 1, 1]], dtype=bool).T
    assert pick_episode(pattern, 8) == (0, True)  # most re-united steps, first on a tie
    assert pick_episode(pattern, 8, formed) == (2, True)  # env 3 never splits, env 1 is shorter
    formed[:, 1] = True
    assert pick_episode(pattern, 8, formed) == (1, True)  # well-formed beats re-united longer
    never = pattern.clone()
    never[2:] = torch.tensor(f4)
    assert pick_episode(never, 8, formed) == (0, False)  # none re-unites: the first that splits
    assert pick_episode(torch.full((3, 2, 8), 8), 8) == (0, False)


def test_render_method_writes_a_gif_of_every_frame_every_th_state(
    artifacts: Artifacts, tmp_path: Path
) -> None:
    drawn = render_method(artifacts, "ia", tmp_path / "ia.gif", seed=3, frame_every=3, num_envs=4)
    expected = len(range(0, ENV.episode_length + 1, 3))  # states 0, 3, 6, 9 of T + 1 = 11
    assert drawn.gif == tmp_path / "ia.gif" and drawn.frames == expected
    assert drawn.method == "IA" and 0 <= drawn.env_index < 4
    assert drawn.reunited <= drawn.split
    steps_formed = drawn.formed * ENV.episode_length  # a share of the T steps
    assert 0 <= drawn.formed <= 1 and steps_formed == pytest.approx(round(steps_formed))
    with Image.open(drawn.gif) as gif:
        assert gif.n_frames == expected
        assert gif.size == (960, 480)
    again = render_method(artifacts, "CE", tmp_path / "ce.gif", frame_every=5, pick=2, num_envs=4)
    assert again.env_index == 2 and again.frames == 3
    with pytest.raises(ValueError, match="pick=4"):
        render_method(artifacts, "CE", tmp_path / "x.gif", pick=4, num_envs=4)


def test_the_docs_document_every_metric_field() -> None:
    documented = set(re.findall(r"^\| `([A-Za-z_0-9.]+)` \|", DOCS.read_text(), flags=re.M))
    for key in (*TEXT_FIELDS, *METRIC_FIELDS):
        assert f"methods.NAME.{key}" in documented, key
    for key in ("schema", "version", "episodes", "seed", "env", "artifacts", "skipped"):
        assert key in documented, key
