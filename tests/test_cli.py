"""The command line: one grammar, the deprecated spellings, --device, help, one-line errors, and
every command end to end (the stage commands on the teachers of one smoke reproduce run)."""

import contextlib
import io
import json
import re
from pathlib import Path

import pytest
import yaml
from PIL import Image

import iamappo
from iamappo import cli
from iamappo.cli import main, parse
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
        ("teacher", ["--formation {8,4}", "{R,R_f,R_a,R_e}", "(default: R", "(default: cpu"]),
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


def test_reproduce_passes_device_and_seed(monkeypatch, tmp_path, capsys) -> None:
    import iamappo.pipeline.reproduce as pipeline

    calls = []

    def reproduce(root, preset, seed=0, progress=True, device="cpu"):
        calls.append((root, preset, seed, device))
        (tmp_path / "report.md").write_text("# r\n\n## The paper's claims\n\nclaims here\n\n## x\n")
        return tmp_path

    monkeypatch.setattr(pipeline, "reproduce", reproduce)
    rc, out, _ = run(["reproduce", "--preset", "smoke", "--seed", "3", "--device", "meta"], capsys)
    assert rc == 0 and calls == [("runs/smoke-seed3", "smoke", 3, "meta")]
    assert "claims here" in out and "report.md" in out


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
