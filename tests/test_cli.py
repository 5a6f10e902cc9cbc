"""The command line: one grammar, the deprecated spellings, --device, help, one-line errors, and
every command end to end (the stage commands on the teachers of one smoke reproduce run)."""

import contextlib
import errno
import io
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from PIL import Image

import iamappo
from iamappo import cli
from iamappo.cli import main, parse
from iamappo.common.errors import ConfigError
from iamappo.env.config import FMAConfig
from iamappo.evaluation.methods import METHODS
from iamappo.mappo.trainer import REWARDS
from iamappo.pipeline.presets import PRESETS
from iamappo.stages import distill, finetune, imitate, teacher


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of ``iamappo ARGV``: main returns, never exits."""
    rc = main(argv)
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


@pytest.fixture
def trained(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> dict[str, object]:
    """Every stage's ``train`` replaced by one that records the config it was given."""
    seen: dict[str, object] = {}
    for stage in (teacher, distill, imitate, finetune):

        def train(config: object, *args: object, _name: str = stage.STAGE, **kw: object) -> Path:
            seen[_name] = config
            return tmp_path

        monkeypatch.setattr(stage, "train", train)
    return seen


STAGE_COMMANDS = {
    "teacher": ["teacher", "--formation", "4", "--out", "o"],
    "distill": ["distill", "--teachers", "a", "b", "--out", "o", "--episodes", "0"],
    "imitate": ["imitate", "--distill", "d", "--out", "o", "--episodes", "0"],
    "finetune": ["finetune", "--rule", "ce", "--distill", "d", "--out", "o"],
}


def device_of(config: object) -> str:
    mappo = getattr(config, "mappo", None)
    return mappo.device if mappo is not None else config.device  # type: ignore[attr-defined]


# ---- parser ----
def test_version_is_printed(capsys) -> None:
    assert iamappo.__version__ == "0.2.0"
    assert run(["--version"], capsys) == (0, "iamappo 0.2.0\n", "")


def test_the_parser_names_match_the_package() -> None:
    assert tuple(METHODS) == cli.METHOD_NAMES
    assert sorted(cli.PRESET_NAMES) == sorted(PRESETS)
    assert tuple(REWARDS) == cli.REWARDS
    assert cli.RULES == finetune.RULES
    assert FMAConfig().formations == cli.FORMATIONS


def test_top_level_help_lists_the_commands_and_ends_with_three_examples(capsys) -> None:
    rc, out, _ = run(["--help"], capsys)
    assert rc == 0
    assert out.rstrip().splitlines()[-3:] == [
        "  iamappo reproduce --preset quick",
        "  iamappo evaluate --pretrained",
        "  iamappo teacher --formation 4 --out runs/t4 mappo.total_env_steps=200000",
    ]
    for command in ("teacher", "distill", "imitate", "finetune", "evaluate-distill", "render"):
        assert f"    {command} " in out or f"    {command}\n" in out
    assert "train-teacher" not in out and "evaluate-student" not in out  # deprecated: hidden


@pytest.mark.parametrize(
    "command, shown",
    [
        ("evaluate", ["(default: 600)", "(default: 12345)", "(default: cpu)", "RAN CE AT LF IL"]),
        ("evaluate-teacher", ["--run DIR", "(default: 600)", "(default: 12345)"]),
        ("reproduce", ["{smoke,quick,paper}", "(default: quick)", "(default: 0)"]),
        (
            "teacher",
            [
                "--formation {8,4}",
                "{R,R+split,R+shape,R+split+shape,R+R_at,R_f,R_a,R_e}",
                "(default: R",
                "(default: cpu",
            ],
        ),
        ("finetune", ["--rule {ce,il} --distill DIR", "(default: cpu"]),
        ("render", ["(default: split)", "(default: 0)"]),
        ("demo", ["(default: 16)", "(default: runs/demo)", "env.episode_length=100"]),
    ],
)
def test_help_shows_defaults_and_choices(command, shown, capsys) -> None:
    rc, out, _ = run([command, "--help"], capsys)
    assert rc == 0
    flat = " ".join(out.split())
    for text in shown:
        assert " ".join(text.split()) in flat, text
    assert "(default: None)" not in out and "(default: False)" not in out
    assert "old_" not in out  # deprecated spellings are hidden


def test_methods_are_case_insensitive() -> None:
    args = parse(["evaluate", "--pretrained", "--methods", "ce", "il", "Ia-mappo"])
    assert args.methods == ["CE", "IL", "IA"]
    assert parse(["evaluate", "--run", "r"]).methods == list(METHODS)
    assert parse(["render", "--pretrained", "--method", "ia", "--out", "a.gif"]).method == "IA"


@pytest.mark.parametrize(
    "argv, moved, warned",
    [
        (["train-teacher", "--formation", "8", "--out", "o"], {"name": "teacher"}, ["teacher"]),
        (["evaluate-teacher", "runs/t"], {"run": "runs/t"}, ["evaluate-teacher --run RUN"]),
        (
            ["evaluate-student", "runs/d", "--teachers", "a", "b"],
            {"name": "evaluate-distill", "run": "runs/d", "teachers": ["a", "b"]},
            ["evaluate-distill", "evaluate-distill --run RUN"],
        ),
        (["imitate", "--student", "d", "--out", "o"], {"distill": "d"}, ["imitate --distill"]),
        (
            ["finetune", "--division", "il", "--student", "d", "--division-dir", "i", "--out", "o"],
            {"rule": "il", "distill": "d", "imitate": "i"},
            ["finetune --rule", "finetune --distill", "finetune --imitate"],
        ),
    ],
)
def test_each_deprecated_spelling_works_and_warns_in_one_line(argv, moved, warned, capsys) -> None:
    args = parse(argv)
    for dest, value in moved.items():
        assert getattr(args, dest) == value
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == len(warned)
    for line, new in zip(lines, warned, strict=True):
        assert re.fullmatch(
            rf"iamappo: '[^']+' is deprecated and will be removed in 0\.3; use 'iamappo {new}'",
            line,
        ), line


def test_the_new_spellings_warn_about_nothing(capsys) -> None:
    parse(["teacher", "--formation", "8", "--out", "o"])
    parse(["evaluate-distill", "--run", "d", "--teachers", "a", "b"])
    parse(["finetune", "--rule", "il", "--distill", "d", "--imitate", "i", "--out", "o"])
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(
    "argv, says",
    [
        ([], "required: COMMAND"),
        (["fly"], "invalid choice: 'fly'"),
        (["reproduce", "--preset", "fast"], "choose from 'smoke', 'quick', 'paper'"),
        (["teacher", "--formation", "5", "--out", "o"], "--formation"),
        (["render", "--pretrained", "--method", "xx", "--out", "a.gif"], "RAN, CE, AT, LF, IL"),
        (["render", "--pretrained", "--method", "ia", "--out", "a.gif", "--env", "16"], "0..15"),
        (["evaluate"], "--run --pretrained"),
        (["evaluate", "--run", "r", "--pretrained"], "not allowed with"),
        (["evaluate", "--pretrained", "--episodes", "1"], "integer >= 2"),
        (["evaluate", "--pretrained", "--workers", "0"], "'0': expected an integer >= 1"),
        (["finetune", "--out", "o"], "required: --rule, --distill"),
        (["evaluate-teacher"], "required: --run"),
        (["distill", "--out", "o", "--teachers", "a", "b", "epochs=2"], "looks like an override"),
        (["demo", "num_agnets=3"], "num_agnets"),
        (["comm", "--config", "missing.yaml"], "missing.yaml"),
        (["teacher", "--formation", "8", "--out", "o", "mappo.lr=1"], "'lr'"),
        (["teacher", "--formation", "8", "--out", "o", "gamma"], "expected section.key=value"),
        (["evaluate-teacher", "--run", "missing"], "missing"),
    ],
)
def test_bad_input_exits_2_with_one_line(argv, says, capsys, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    rc, out, err = run(argv, capsys)
    assert (rc, out) == (2, "")
    assert err.count("\n") == 1 and err.startswith("iamappo"), err
    assert says in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["sweep", "--preset", "smoke", "--out", "o"], "iamappo sweep needs Ray: pip install"),
        (["aggregate", "."], "aggregating over seeds needs rliable: pip install"),
    ],
)
def test_without_the_sweep_extra_sweep_and_aggregate_name_the_install(argv, says, tmp_path) -> None:
    """A bare ``pip install -e .`` has neither Ray, rliable nor scipy (only the extras bring
    them): the commands still end in one line that says what to install, not a traceback. A
    fresh interpreter, so that no module the test session imported hides an import at load."""
    for s in (0, 1):
        (tmp_path / f"seed-{s}").mkdir()
    blocked = "; ".join(f"sys.modules[{m!r}] = None" for m in ("ray", "rliable", "scipy"))
    code = f"import sys; {blocked}; from iamappo.cli import main; sys.exit(main({argv!r}))"
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert says in done.stderr and "'.[sweep]'" in done.stderr
    assert not (tmp_path / "o").exists()


# ---- one grammar, one loader ----
@pytest.mark.parametrize("pair", ["mappo.actor_lr=3e-4", "actor_lr=3e-4"])
def test_a_section_key_or_a_bare_key_sets_a_field(pair, trained, capsys) -> None:
    argv = [*STAGE_COMMANDS["teacher"], pair, "env.episode_length=50", "hidden_sizes=[32, 32]"]
    assert run(argv, capsys)[0] == 0
    config = trained["teacher"]
    assert config.mappo.actor_lr == 3e-4 and isinstance(config.mappo.actor_lr, float)
    assert config.env.episode_length == 50 and config.mappo.hidden_sizes == (32, 32)
    assert config.formation == 4


@pytest.mark.parametrize(
    "stage, pairs, check",
    [
        ("distill", ["lr=3e-4", "epochs=2"], lambda c: (c.lr, c.epochs) == (3e-4, 2)),
        ("imitate", ["features=o", "epochs=3"], lambda c: (c.features, c.epochs) == ("o", 3)),
        (
            "finetune",
            ["w_at=0.5", "total_env_steps=100", "mappo.num_envs=4"],
            lambda c: (c.w_at, c.mappo.total_env_steps, c.mappo.num_envs) == (0.5, 100, 4),
        ),
    ],
)
def test_every_stage_takes_the_same_overrides(stage, pairs, check, trained, capsys) -> None:
    assert run([*STAGE_COMMANDS[stage], *pairs], capsys)[0] == 0
    assert check(trained[stage])


def test_finetune_at_names_the_at_run_ia_takes(monkeypatch, tmp_path, capsys) -> None:
    given: dict[str, object] = {}

    def train(config: object, *args: object, **kw: object) -> Path:
        given.update(config=config, at_dir=kw.get("at_dir"))
        return tmp_path

    monkeypatch.setattr(finetune, "train", train)
    argv = ["finetune", "--rule", "il", "--distill", "d", "--imitate", "i", "--out", "o"]
    assert run([*argv, "--at", "a", "from_at=start"], capsys)[0] == 0
    assert given["config"].from_at == "start" and given["at_dir"] == "a"
    assert run(argv, capsys)[0] == 0
    assert given["config"].from_at == "no" and given["at_dir"] is None
    rc, _, err = run([*STAGE_COMMANDS["finetune"], "from_at=start"], capsys)
    assert rc == 2 and "FinetuneConfig.from_at" in err and "only rule 'il'" in err


def test_env_commands_take_bare_and_env_prefixed_keys() -> None:
    config = cli.env_config(parse(["comm", "env.episode_length=10", "k_e=5"]))
    assert (config.episode_length, config.k_e) == (10, 5.0)


def test_config_file_then_flags_then_overrides(trained, capsys, tmp_path) -> None:
    path = tmp_path / "teacher.yaml"
    path.write_text(
        yaml.safe_dump(
            {"reward": "R_f", "env": {"episode_length": 30}, "mappo": {"device": "meta"}}
        )
    )
    base = [*STAGE_COMMANDS["teacher"], "--config", str(path)]
    assert run(base, capsys)[0] == 0
    config = trained["teacher"]
    assert (config.reward, config.env.episode_length, config.mappo.device) == ("R_f", 30, "meta")
    assert run([*base, "--reward", "R_a", "--device", "cpu", "episode_length=40"], capsys)[0] == 0
    config = trained["teacher"]
    assert (config.reward, config.env.episode_length, config.mappo.device) == ("R_a", 40, "cpu")
    assert run([*base, "--device", "cpu", "mappo.device=meta"], capsys)[0] == 0
    assert trained["teacher"].mappo.device == "meta"


@pytest.mark.parametrize("stage", sorted(STAGE_COMMANDS))
def test_device_reaches_the_stage_config(stage, trained, capsys) -> None:
    assert run(STAGE_COMMANDS[stage], capsys)[0] == 0
    assert device_of(trained[stage]) == "cpu"
    assert run([*STAGE_COMMANDS[stage], "--device", "meta"], capsys)[0] == 0
    assert device_of(trained[stage]) == "meta"


def test_deprecated_command_runs_the_new_one(trained, capsys) -> None:
    rc, out, err = run(["train-teacher", "--formation", "8", "--out", "o"], capsys)
    assert rc == 0 and "teacher F8 written to" in out
    assert err.count("\n") == 1 and "use 'iamappo teacher'" in err
    assert trained["teacher"].formation == 8


def test_reproduce_passes_device_seed_and_jobs(monkeypatch, tmp_path, capsys) -> None:
    import iamappo.pipeline.reproduce as pipeline

    calls = []

    def reproduce(root, preset, seed=0, progress=True, device="cpu", task=None, jobs=1):
        calls.append((root, preset, seed, device, task, jobs))
        (tmp_path / "report.md").write_text("# r\n\n## The paper's claims\n\nclaims here\n\n## x\n")
        return tmp_path

    monkeypatch.setattr(pipeline, "reproduce", reproduce)
    rc, out, _ = run(["reproduce", "--preset", "smoke", "--seed", "3", "--device", "meta"], capsys)
    assert rc == 0 and calls == [("runs/smoke-seed3", "smoke", 3, "meta", None, 1)]
    assert "claims here" in out and "report.md" in out
    rc, _, _ = run(["reproduce", "--preset", "smoke", "--task", "mpe-0.1s", "--jobs", "2"], capsys)
    assert rc == 0 and calls[-1] == ("runs/smoke", "smoke", 0, "cpu", "mpe-0.1s", 2)
    rc, _, err = run(["reproduce", "--preset", "smoke", "--jobs", "0"], capsys)
    assert rc == 2 and "--jobs" in err


def test_task_flag_sets_the_named_reading_of_the_task(tmp_path, capsys) -> None:
    from iamappo.cli import _teacher_config, build_parser

    parser = build_parser()
    for task, substeps, radius in (("mpe-0.1s", 1, 1.2), ("v2", 10, 1.8), (None, 10, 1.8)):
        argv = ["teacher", "--formation", "4", "--out", str(tmp_path / "t")]
        argv += ["--task", task] if task else []
        config = _teacher_config(parser.parse_args([*argv, "env.episode_length=30"]))
        assert (config.env.substeps, config.env.evasion_radius) == (substeps, radius)
        assert config.env.episode_length == 30 and config.env.task_name == (task or "v2")
    rc, _, err = run(["demo", "--task", "v3"], capsys)
    assert rc == 2 and "--task" in err and "mpe-0.1s" in err


# ---- end to end ----
def test_demo_writes_a_gif_and_a_reward_plot(tmp_path, capsys) -> None:
    out = tmp_path / "demo"
    rc, printed, _ = run(
        ["demo", "--out", str(out), "--episodes", "2", "episode_length=20"], capsys
    )
    assert rc == 0
    gif = Image.open(out / "demo.gif")
    assert gif.n_frames == 11  # initial state + every 2nd of 20 steps
    assert Image.open(out / "demo_rewards.png").size[0] > 0
    assert "CE/RAN-MAPPO" in printed and "demo.gif" in printed


def test_comm_prints_table_iii(capsys) -> None:
    rc, out, _ = run(["comm", "--episodes", "2", "env.episode_length=10"], capsys)
    assert rc == 0
    assert "| centralised | 0.72 | 0.01 |" in out


@pytest.fixture(scope="module")
def smoke(tmp_path_factory) -> tuple[Path, str]:
    """``iamappo reproduce --preset smoke`` once: its run directory and what it printed."""
    root = tmp_path_factory.mktemp("cli") / "smoke"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(io.StringIO()):
        assert main(["reproduce", "--preset", "smoke", "--out", str(root)]) == 0
    return root, printed.getvalue()


def test_reproduce_prints_the_claims_and_where_the_report_is(smoke) -> None:
    root, printed = smoke
    assert "| claim | ours | verdict |" in printed
    assert f"wrote {root / 'report' / 'report.md'}" in printed


def test_evaluate_prints_a_compact_table_and_writes_every_field(smoke, tmp_path, capsys) -> None:
    out = tmp_path / "ev"
    argv = ["evaluate", "--run", str(smoke[0]), "--episodes", "4", "--methods", "ce", "ia"]
    rc, printed, _ = run([*argv, "--out", str(out)], capsys)
    assert rc == 0
    lines = printed.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("method"))
    assert "R/episode ± 95% CI" in lines[header] and "kB/episode" in lines[header]
    assert [line.split()[0] for line in lines[header + 1 : header + 3]] == ["CE", "IA"]
    assert all(len(line) <= 80 for line in lines[header : header + 3])
    assert "higher (closer to 0) is better" in printed and "deterministic" in printed
    assert f"wrote metrics.json, metrics.csv, metrics.md to {out}" in printed
    doc = json.loads((out / "metrics.json").read_text())
    assert set(doc["methods"]) == {"CE", "IA"} and "disconnections" in doc["methods"]["CE"]


def test_evaluate_of_a_run_without_fine_tuning_skips_only_at_and_ia(
    smoke, tmp_path, capsys
) -> None:
    partial = tmp_path / "run"
    for stage in ("distill", "imitate"):
        shutil.copytree(smoke[0] / stage, partial / stage)
    out = tmp_path / "ev"
    argv = ["evaluate", "--run", str(partial), "--episodes", "2", "--workers", "2"]
    rc, printed, _ = run([*argv, "--out", str(out)], capsys)
    assert rc == 0
    doc = json.loads((out / "metrics.json").read_text())
    assert list(doc["methods"]) == [name for name in METHODS if name not in ("AT", "IA")]
    assert doc["artifacts"]["finetune_ce"] is None and doc["artifacts"]["imitate"] is not None
    for name, stage in (("AT", "finetune_ce"), ("IA", "finetune_il")):
        assert f"skipped {name}: method {name} needs the {stage} artifact" in printed
        assert f"its {stage} stage" in printed
    rc, _, err = run(
        ["evaluate", "--run", str(partial), "--methods", "AT", "--out", str(out)], capsys
    )
    assert rc != 0 and "no method could be evaluated" in err


def test_render_says_what_it_drew(smoke, tmp_path, capsys) -> None:
    gif = tmp_path / "ia.gif"
    rc, out, _ = run(
        ["render", "--run", str(smoke[0]), "--method", "ia", "--out", str(gif)], capsys
    )
    assert rc == 0 and gif.exists()
    assert re.fullmatch(
        rf"wrote {re.escape(str(gif))}: IA-MAPPO, episode \d+ of 16 seeded episodes \(seed 0\), "
        r".+; pass --env N to draw another\n",
        out,
    ), out
    argv = ["render", "--run", str(smoke[0]), "--method", "CE", "--out", str(gif), "--env", "3"]
    rc, out, _ = run([*argv, "--seed", "2"], capsys)
    assert rc == 0 and "CE-MAPPO, episode 3 of 16 seeded episodes (seed 2), as asked" in out


def test_the_stage_commands_chain_through_their_directories(smoke, tmp_path, capsys) -> None:
    root = smoke[0]
    t = str(tmp_path / "teacher4")
    tiny = ["mappo.total_env_steps=40", "mappo.num_envs=4", "mappo.rollout_steps=5"]
    rc, out, _ = run(
        ["teacher", "--formation", "4", "--out", t, *tiny, "episode_length=10"], capsys
    )
    assert rc == 0 and f"teacher F4 written to {t}" in out
    rc, out, _ = run(["evaluate-teacher", "--run", t, "--episodes", "2"], capsys)
    assert rc == 0 and all(f"\n{row} " in out for row in ("teacher", "scripted", "random"))

    teachers = [str(root / "teacher8"), str(root / "teacher4")]
    s, i, f = (str(tmp_path / d) for d in ("distill", "imitate", "finetune_il"))
    small = ["episodes_per_teacher=2", "holdout_episodes=1", "num_envs=2", "epochs=2"]
    argv = ["distill", "--teachers", *teachers, "--out", s, "--episodes", "2", *small]
    rc, out, _ = run(argv, capsys)
    assert rc == 0 and "F8: action MSE" in out and "F4: action MSE" in out
    rc, out, _ = run(
        ["evaluate-distill", "--run", s, "--teachers", *teachers, "--episodes", "2"], capsys
    )
    assert rc == 0 and "F4: action MSE" in out

    small = ["episodes=4", "heldout_episodes=2", "epochs=2"]
    rc, out, _ = run(["imitate", "--distill", s, "--out", i, "--episodes", "4", *small], capsys)
    assert rc == 0 and "agreement/F8" in out

    rc, _, err = run(["finetune", "--rule", "il", "--distill", s, "--out", f, *tiny], capsys)
    assert rc == 2 and err.count("\n") == 1 and "imitate" in err
    argv = ["finetune", "--rule", "il", "--distill", s, "--imitate", i, "--out", f, *tiny]
    rc, out, _ = run(argv, capsys)
    assert rc == 0 and "IA-MAPPO" in out
    finetune.load(f, s, i)
    rc, _, err = run(argv, capsys)  # the run exists: refused without --resume
    assert rc == 1 and err.count("\n") == 1 and "already holds a run" in err


# ---- one clear line for every user error (exit 2; the traceback only with --debug) ----
NOT_UTF8 = os.fsdecode(b"runs/bad\xff")
"""A path that is not UTF-8 (its byte 0xff becomes a lone surrogate in str)."""
RENDER_CE = ["render", "--pretrained", "--method", "CE", "--out"]


def one_line(rc: int, out: str, err: str) -> str:
    """The one line of a refused command (exit 2, nothing on stdout, no traceback)."""
    assert (rc, out) == (2, ""), (rc, out, err)
    assert err.count("\n") == 1 and err.startswith("iamappo"), err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize(
    "argv, says",
    [
        (["comm", "--episodes", "0"], "integer >= 1"),
        (["evaluate", "--pretrained", "--episodes", "1"], "integer >= 2"),
        (["evaluate", "--pretrained", "--workers", "0"], "'0': expected an integer >= 1"),
        (["evaluate", "--pretrained", "--methods", "XYZ"], "unknown method 'XYZ'"),
        (["distill", "--teachers", "a", "b", "--out", "o", "--episodes", "-1"], "integer >= 0"),
        (["imitate", "--distill", "d", "--out", "o", "--episodes", "-1"], "integer >= 0"),
        (["evaluate-teacher", "--run", "r", "--episodes", "0"], "integer >= 1"),
        (["plot", "r", "--out", "p.png", "--window", "0"], "integer >= 1"),
        ([*RENDER_CE, "a.gif", "--seed", "99999999999999999999"], "--seed"),
        (["evaluate", "--pretrained", "--seed", "-1"], "--seed"),
        (["reproduce", "--seed", str(2**32)], "--seed"),
        (["comm", "--seed", "1e3"], "--seed"),
        (["demo", "--seed", "x"], "--seed"),
        (["evaluate-distill", "--run", "d", "--teachers", "a", "b", "--seed", "-2"], "--seed"),
        (["distill", "--teachers", "a", "b", "--out", "o", "--seed", str(2**40)], "--seed"),
        ([*RENDER_CE, "a.png"], "'.gif'"),
        (["plot", "r", "--out", "p.txt"], "--out"),
    ],
)
def test_counts_seeds_and_file_types_are_refused_before_any_work(
    argv, says, trained, capsys, tmp_path, monkeypatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert says in one_line(*run(argv, capsys))
    assert trained == {}  # no stage was trained
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "command",
    [
        ["teacher", "--formation", "4", "--out", "{}"],
        ["distill", "--teachers", "a", "b", "--out", "{}"],
        ["imitate", "--distill", "d", "--out", "{}"],
        ["finetune", "--rule", "ce", "--distill", "d", "--out", "{}"],
        ["reproduce", "--preset", "smoke", "--out", "{}"],
        ["evaluate", "--pretrained", "--out", "{}"],
        ["demo", "--out", "{}"],
        ["render", "--pretrained", "--method", "CE", "--out", "{}.gif"],
        ["plot", "r", "--out", "{}.png"],
    ],
)
@pytest.mark.parametrize("where", ["file", "file/under"])
def test_an_out_that_is_a_file_or_under_one_is_refused_before_any_work(
    command, where, trained, capsys, tmp_path, monkeypatch
) -> None:
    monkeypatch.chdir(tmp_path)
    Path("file").write_text("not a directory\n")
    if command[0] in ("render", "plot") and where == "file":
        Path("file.gif").mkdir()  # a file option that names a directory
        Path("file.png").mkdir()
    argv = [part.replace("{}", where) for part in command]
    err = one_line(*run(argv, capsys))
    assert "--out" in err and "file" in err
    assert trained == {}
    assert Path("file").read_text() == "not a directory\n"


@pytest.mark.parametrize(
    "argv",
    [
        ["teacher", "--formation", "4", "--out", NOT_UTF8],
        ["evaluate", "--run", NOT_UTF8, "--episodes", "2"],
        ["comm", "--config", NOT_UTF8 + ".yaml"],
        ["distill", "--teachers", NOT_UTF8, "b", "--out", "o"],
        ["plot", NOT_UTF8, "--out", "p.png"],
    ],
)
def test_a_path_that_is_not_utf8_is_refused_up_front(
    argv, trained, capsys, tmp_path, monkeypatch
) -> None:
    monkeypatch.chdir(tmp_path)
    err = one_line(*run(argv, capsys))
    assert "not UTF-8" in err and "runs/bad" in err
    assert trained == {} and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "content, says",
    [
        (b"env: {episode_length: [1,\n", "not valid YAML"),
        (bytes(range(256)), "not a text file"),
        (b"- 1\n- 2\n", "mapping"),
    ],
)
def test_a_bad_config_file_is_one_line(content, says, capsys, tmp_path) -> None:
    path = tmp_path / "c.yaml"
    path.write_bytes(content)
    err = one_line(*run(["comm", "--config", str(path)], capsys))
    assert says in err and str(path) in err


def test_debug_shows_the_traceback(capsys, tmp_path) -> None:
    missing = str(tmp_path / "missing.yaml")
    command = ["comm", "--config", missing]
    one_line(*run(command, capsys))
    for argv in (["--debug", *command], [*command, "--debug"]):
        with pytest.raises(ConfigError, match="no such config file"):
            main(argv)
    assert parse(["--debug", "comm"]).debug and parse(["comm", "--debug"]).debug
    assert not parse(["comm"]).debug


def test_plot_refuses_a_directory_without_training_curves(smoke, capsys, tmp_path) -> None:
    root = smoke[0]
    err = one_line(*run(["plot", str(root / "evaluate"), "--out", str(tmp_path / "p.png")], capsys))
    assert "evaluate" in err and "not a training run" in err
    err = one_line(*run(["plot", str(tmp_path), "--out", str(tmp_path / "p.png")], capsys))
    assert "metrics.csv" in err
    argv = ["plot", str(root / "teacher8"), "--out", str(tmp_path / "p.png"), "--columns", "nope"]
    err = one_line(*run(argv, capsys))
    assert "'nope'" in err and "episode/R" in err
    assert not (tmp_path / "p.png").exists()


def test_distill_refuses_an_evaluation_seed_it_trains_on_before_training(trained, capsys) -> None:
    argv = [*STAGE_COMMANDS["distill"][:-2], "--episodes", "2", "--seed", "1"]
    err = one_line(*run(argv, capsys))
    assert "--seed 1" in err and "trained on" in err
    assert trained == {}


TINY_TEACHER = [
    "teacher", "--formation", "4", "mappo.total_env_steps=40", "mappo.num_envs=4",
    "mappo.rollout_steps=5", "episode_length=10",
]  # fmt: skip


def test_a_full_disk_is_one_line_naming_the_device(monkeypatch, capsys, tmp_path) -> None:
    import iamappo.common.artifact as artifact

    def full(path, data):  # what a write on a full disk raises: no file name
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(artifact, "write_atomic", full)
    out = tmp_path / "t4"
    rc, printed, err = run([*TINY_TEACHER, "--out", str(out)], capsys)
    assert (rc, printed) == (2, "") and "Traceback" not in err
    err = err.splitlines()[-1]  # after the progress bar
    assert err.startswith("iamappo: file error: no space left on ")
    mount = cli.mount_point(out)
    assert f"no space left on {cli.device_of(mount)} (mounted at {mount})" in err
    assert str(out) in err and "intact" in err and "--resume" in err
    assert cli.device_of(mount)  # a device name, or at least its number


@pytest.mark.parametrize(
    "error, says",
    [
        (OSError(errno.EROFS, os.strerror(errno.EROFS)), "read-only"),
        (PermissionError(errno.EACCES, os.strerror(errno.EACCES)), "permission denied"),
    ],
)
def test_a_read_only_disk_is_one_line(error, says, monkeypatch, capsys, tmp_path) -> None:
    import iamappo.common.artifact as artifact

    def refuse(path, data):
        if isinstance(error, PermissionError):
            error.filename = str(path)  # open() names the file it may not write
        raise error

    monkeypatch.setattr(artifact, "write_atomic", refuse)
    argv = ["evaluate", "--pretrained", "--methods", "CE", "--episodes", "2"]
    err = one_line(*run([*argv, "--out", str(tmp_path / "ev")], capsys))
    assert says in err.lower() and str(tmp_path / "ev") in err


@pytest.mark.parametrize(
    "tamper, says",
    [
        (lambda d: "[]", "not an iamappo artifact record"),
        (lambda d: json.dumps({k: v for k, v in d.items() if k != "network"}), "'network'"),
        (lambda d: json.dumps({**d, "network": {"obs_dim": 34, "act_dim": 2}}), "hidden_sizes"),
        (lambda d: "{not json", "not valid JSON"),
        (lambda d: json.dumps({**d, "stage": "distill"}), "not one of stage teacher"),
    ],
)
def test_a_tampered_record_is_one_line_naming_the_file(
    tamper, says, smoke, capsys, tmp_path
) -> None:
    run_dir = tmp_path / "teacher8"
    shutil.copytree(smoke[0] / "teacher8", run_dir)
    record = run_dir / "artifact.json"
    record.write_text(tamper(json.loads(record.read_text())))
    err = one_line(*run(["evaluate-teacher", "--run", str(run_dir), "--episodes", "2"], capsys))
    assert says in err and str(run_dir) in err and "AttributeError" not in err


# ---- overrides are type-checked (issue 11, item 5), on the command line ----
def test_a_float_override_in_e_notation_is_a_float(trained, capsys) -> None:
    assert run([*STAGE_COMMANDS["teacher"], "mappo.actor_lr=3e-4"], capsys)[0] == 0
    lr = trained["teacher"].mappo.actor_lr
    assert lr == 3e-4 and type(lr) is float


@pytest.mark.parametrize(
    "pair, field",
    [
        ("env.contacts=disabled", "contacts"),  # was: contacts stayed on
        ("env.episode_length=true", "episode_length"),  # was: 1
        ("mappo.total_env_steps=1.5", "total_env_steps"),  # was: accepted
    ],
)
def test_an_override_of_the_wrong_type_is_refused_naming_the_field(
    pair, field, trained, capsys
) -> None:
    err = one_line(*run([*STAGE_COMMANDS["teacher"], pair], capsys))
    assert field in err and pair.split("=")[1] in err.lower()
    assert trained == {}
