"""The report's claims, tables and figures on hand-built summaries, and the report stage on a
hand-built run."""

import json
import os
import re
from pathlib import Path

import pytest
import torch
from PIL import Image
from stage_records import record, write_stages

from iamappo.common.artifact import read_artifact
from iamappo.common.errors import CheckpointError, ConfigError
from iamappo.common.networks import GaussianActor
from iamappo.common.runlog import RunLog
from iamappo.env.config import FMAConfig
from iamappo.evaluation import report
from iamappo.evaluation.evaluate import evaluate_methods, write
from iamappo.evaluation.methods import Artifacts
from iamappo.evaluation.report import (
    READS,
    check_claims,
    claims_markdown,
    communication_markdown,
    methods_markdown,
    plot_events,
    plot_returns,
    r_at_trend,
    report_config,
    write_report,
)
from iamappo.hierarchy.rules import DivisionPolicy, division_feature_dim
from iamappo.mappo.trainer import EPISODE_COLUMNS
from iamappo.pipeline.processes import worker_context
from iamappo.stages.teacher import TeacherConfig

ENV = FMAConfig(episode_length=10)


def summary(r: float, comm_kb: float, up_kb: float = 0.0) -> dict[str, float]:
    return {
        "R_per_episode": r,
        "R_per_episode_ci95": 5.0,
        "R_per_step": r / 200,
        "R_per_step_ci95": 0.025,
        "R_f": r / 4,
        "R_a": r / 4,
        "R_e": r / 2,
        "R_at": -10.0,
        "collisions": 3.0,
        "disconnections": 100.0,
        "out_of_area": 2.0,
        "switches": 50.0,
        "comm_up_kB": up_kb,
        "comm_down_kB": comm_kb - up_kb,
        "comm_overall_kB": comm_kb,
        "formation_ok": 0.7,
        "split_share": 0.4,
        "R_at_per_split_step": -10.0 / (0.4 * 200),
    }


PAPERLIKE = {
    "RAN": summary(-2000, 14.6, 14.4),
    "CE": summary(-800, 14.6, 14.4),
    "AT": summary(-700, 14.6, 14.4),
    "LF": summary(-830, 11.38, 11.2),
    "IL": summary(-850, 4.7),
    "IA": summary(-870, 4.8),
    "Scripted-CE": summary(-900, 14.6, 14.4),
    "Scripted-IL": summary(-1900, 4.6),
    "Local": summary(-1000, 4.7),
}


def verdicts(methods, r_at=None) -> dict[str, bool | None]:
    return {c.text: c.holds for c in check_claims(methods, r_at or {})}


def test_claims_hold_on_a_paperlike_outcome() -> None:
    got = verdicts(PAPERLIKE, {"CE": (-150.0, -100.0), "IL": (-60.0, -40.0)})
    assert all(got.values()), got
    assert len(got) == 13


def test_each_claim_can_fail() -> None:
    bad = dict(PAPERLIKE)
    bad["RAN"] = summary(-500, 14.6, 14.4)  # no longer the worst
    bad["IL"] = summary(-700, 9.0)  # beats CE; over half of LF's 11.38
    bad["IA"] = summary(-881, 4.8)  # 10.1 % more penalty than CE
    bad["AT"] = summary(-801, 14.6, 14.4)
    bad["Scripted-CE"] = summary(-19, 14.6, 14.4)  # 53 lines of control beat CE and AT
    got = verdicts(bad, {"CE": (-100.0, -150.0)})
    assert got["RAN-MAPPO is the worst on average R(t)"] is False
    assert got["CE-MAPPO beats IL-MAPPO"] is False
    assert got["AT-MAPPO >= CE-MAPPO"] is False
    assert got["IA-MAPPO within 10 % of CE-MAPPO"] is False
    assert got["IL-MAPPO communication well under half of CE and LF"] is False
    assert got["IA-MAPPO communication well under half of CE and LF"] is True
    assert got["R_at improves during fine-tuning under CE (Fig. 4b)"] is False
    pays = "Learning pays: {} beats the scripted controller under the {}"
    assert got[pays.format("CE", "central rule")] is False
    assert got[pays.format("AT", "central rule")] is False
    assert got[pays.format("IA", "same pi_f")] is True  # -881 against Scripted-IL's -1900
    adds = next(text for text in got if text.startswith("What imitation adds"))
    assert got[adds] is True  # IL -700 against Local's -1000
    assert verdicts(dict(bad, Local=summary(-699, 4.7)))[adds] is False
    # exactly at 10 %: still within
    edge = dict(PAPERLIKE, IA=summary(-880, 4.8))
    assert verdicts(edge)["IA-MAPPO within 10 % of CE-MAPPO"] is True


def test_missing_methods_are_not_measured() -> None:
    got = verdicts({"CE": PAPERLIKE["CE"]})
    assert got["CE-MAPPO beats IL-MAPPO"] is None
    assert got["RAN-MAPPO is the worst on average R(t)"] is None
    assert "not measured" in claims_markdown(check_claims({"CE": PAPERLIKE["CE"]}, {}))


def test_r_at_trend_averages_the_first_and_last_fifth(tmp_path: Path) -> None:
    log = RunLog(tmp_path, ("episode/R_at",), tensorboard=False)
    values = [-10.0, -9.0, -8.0, -7.0, -6.0, -5.0, -4.0, -3.0, -2.0, -1.0]
    log.log(1, {})  # an iteration with no finished episode
    for step, v in enumerate(values, start=2):
        log.log(step, {"episode/R_at": v})
    log.close()
    assert r_at_trend(tmp_path / "metrics.csv") == (-9.5, -1.5)
    empty = RunLog(tmp_path / "empty", ("episode/R_at",), tensorboard=False)
    empty.log(1, {})
    empty.close()
    with pytest.raises(ValueError, match="no finished episodes"):
        r_at_trend(tmp_path / "empty" / "metrics.csv")


def test_tables_and_figures(tmp_path: Path) -> None:
    table = communication_markdown(PAPERLIKE)
    assert "| CE | 14.40 | 0.20 | 14.60 | CE/RAN-MAPPO | 11.70 | 1.44 | 13.14 |" in table
    assert "| IL | - | 4.70 | 4.70 | IL-MAPPO |" in table
    assert methods_markdown(PAPERLIKE).count("\n") == 1 + len(PAPERLIKE)
    # the group figures beside R_f = 0; an evaluation from before them shows a dash
    grouped = {"AT": {**PAPERLIKE["AT"], "formation_ok_collapsed": 0.38, "group_spread": 0.31}}
    row = methods_markdown(grouped).splitlines()[-1].split(" | ")
    assert row[-5:-2] == ["70%", "38%", "0.31"]
    assert methods_markdown({"AT": PAPERLIKE["AT"]}).splitlines()[-1].split(" | ")[-4:-2] == [
        "—",
        "—",
    ]
    for plot in (plot_returns, plot_events):
        out = plot(PAPERLIKE, tmp_path / f"{plot.__name__}.png")
        assert Image.open(out).size[0] > 300


def log(run: Path, columns: tuple[str, ...], rows: list[dict[str, float]]) -> None:
    table = RunLog(run, columns, tensorboard=False)
    for step, row in enumerate(rows, start=1):
        table.log(step, row)
    table.close()


def make_run(root: Path) -> Path:
    """A reproduce run's layout: untrained networks as the stages' artifacts, hand-written
    ``metrics.csv`` logs (R_at rises under CE, falls under IL) and an evaluation of them."""
    torch.manual_seed(0)
    actor = GaussianActor(ENV.team_obs_dim, 2, (16,), init_log_std=-0.5)
    pi_f = DivisionPolicy(
        division_feature_dim(ENV.num_agents, ENV.num_formations), ENV.num_formations, (8,)
    )
    write_stages(root, ENV, actor, pi_f)
    mappo = ("env_steps", *EPISODE_COLUMNS)
    for rule, r_at in (("ce", (-9.0, -1.0)), ("il", (-1.0, -9.0))):
        run = root / f"finetune_{rule}"
        rows = [
            {"env_steps": 40.0 * k, "episode/R_at": r_at[0] if k < 5 else r_at[1]}
            for k in range(10)
        ]
        log(run, mappo, [{**row, "episode/R": -100.0} for row in rows])
    for c in (8, 4):
        config = TeacherConfig(formation=c).to_dict()
        record(root / f"teacher{c}", ENV, "teacher", "actor", actor, config, {})
        log(root / f"teacher{c}", mappo, [dict.fromkeys(mappo, -1.0)] * 3)
    log(root / "distill", ("loss/distill", "holdout/mse"), [{"loss/distill": 1.0}] * 3)
    imitation = ("loss/train", "loss/heldout", "agreement/heldout")
    log(root / "imitate", imitation, [{c: 0.5 for c in imitation}] * 3)
    write(evaluate_methods(Artifacts.in_run(root), episodes=2, seed=5), root / "evaluate")
    return root


def test_write_report_writes_the_report_its_figures_and_gif_into_its_record(
    tmp_path: Path,
) -> None:
    root = make_run(tmp_path / "run")
    out = write_report(root, tmp_path / "report", report_config("smoke", 3))
    got = read_artifact(out, stage="report", kind="report")  # every file's sha256 checked
    figures = ["fig3_returns.png", "fig4a_events.png", "fig4b_r_at.png", "fig4c_r_at_parts.png"]
    figures += [f"curves_{name}.png" for name in ("teacher8", "teacher4", "distill", "imitate")]
    assert sorted(got.files) == sorted(["report.md", *figures, "episode_IA.gif"])
    assert got.config == {"preset": "smoke", "gif_seed": 3}
    # bound to every stage whose files it read: the evaluation and each stage's log
    assert got.upstream == {name: read_artifact(root / name).identity() for name in READS}
    assert set(READS) == {"teacher8", "teacher4", "distill", "imitate", "finetune_ce",
                          "finetune_il", "evaluate"}  # fmt: skip
    text = got.read("report.md").decode()
    assert sorted(re.findall(r"!\[[^]]*\]\(([^)]+)\)", text)) == sorted(
        [*figures, "episode_IA.gif"]
    )
    assert "preset `smoke`" in text and "(seed 3)" in text
    assert "| CE | 0.72 | 0.01 | 0.73 | CE/RAN-MAPPO | 11.70 | 1.44 | 13.14 |" in text
    assert "| R_at improves during fine-tuning under CE (Fig. 4b) | " in text
    verdicts = dict(re.findall(r"^\| (R_at improves .*?) \| .* \| (.*) \|$", text, flags=re.M))
    assert verdicts == {
        "R_at improves during fine-tuning under CE (Fig. 4b)": "holds",
        "R_at improves during fine-tuning under IL (Fig. 4b)": "**does not hold**",
    }
    for png in figures:
        assert Image.open(out / png).size[0] > 300
    with Image.open(out / "episode_IA.gif") as gif:
        assert gif.n_frames == ENV.episode_length // 2 + 1


def test_the_gif_drawn_in_a_process_beside_the_plots_is_the_same_report(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = make_run(tmp_path / "run")
    here = read_artifact(write_report(root, tmp_path / "here", report_config("smoke", 3)))
    apart = write_report(
        root, tmp_path / "apart", report_config("smoke", 3), mp_context=worker_context()
    )
    assert read_artifact(apart).files == here.files  # every file's sha256, the GIF's among them
    monkeypatch.setattr(report, "render_method", _fail_naming_the_process)
    with pytest.raises(ConfigError, match=r"rendered in process \d+$") as raised:
        write_report(
            root, tmp_path / "failed", report_config("smoke", 3), mp_context=worker_context()
        )
    assert int(str(raised.value).split()[-1]) != os.getpid()
    assert not (tmp_path / "failed" / "artifact.json").exists()


def _fail_naming_the_process(*args: object, **kwargs: object) -> None:
    raise ConfigError(f"rendered in process {os.getpid()}")


def test_write_report_refuses_metrics_altered_after_the_evaluation(tmp_path: Path) -> None:
    root = make_run(tmp_path / "run")
    metrics = root / "evaluate" / "metrics.json"
    doc = json.loads(metrics.read_text())
    doc["methods"]["CE"]["R_per_episode"] = 0.0
    metrics.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match=r"metrics\.json is corrupt"):
        write_report(root, tmp_path / "report", report_config("smoke", 3))
    assert not (tmp_path / "report" / "artifact.json").exists()
