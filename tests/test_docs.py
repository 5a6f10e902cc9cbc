"""The docs hold: README's Python examples run, links resolve, and every command, import, path and
dotted name the docs give exists in the code under that name (no old spelling survives)."""

from __future__ import annotations

import argparse
import ast
import importlib
import re
import shlex
from pathlib import Path

import pytest

from iamappo.cli import build_parser
from iamappo.common.config import ConfigBase, load_config, parse_overrides
from iamappo.common.errors import ConfigError
from iamappo.env.config import FMAConfig
from iamappo.pipeline.presets import preset
from iamappo.pipeline.sweep import grid_cells
from iamappo.stages.distill import DistillConfig
from iamappo.stages.finetune import FinetuneConfig
from iamappo.stages.imitate import ImitateConfig
from iamappo.stages.teacher import TeacherConfig

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = [README, *sorted((ROOT / "docs").glob("*.md"))]
TEXT = {path: path.read_text() for path in DOCS}
BLOCKS = re.findall(r"```python\n(.*?)```", TEXT[README], flags=re.DOTALL)

CONFIGS: dict[str, type[ConfigBase]] = {
    "teacher": TeacherConfig,
    "distill": DistillConfig,
    "imitate": ImitateConfig,
    "finetune": FinetuneConfig,
    "demo": FMAConfig,
    "comm": FMAConfig,
}
"""The config class whose ``section.key=value`` overrides each command takes."""

SYNOPSIS = re.compile(r"[\[\]|…]|\bNAME\b")
"""Marks of a usage synopsis (``--preset quick|paper [--out runs/NAME]``), not a command."""


def _name(path: Path) -> str:
    return str(path.relative_to(ROOT))


def _fenced(text: str, language: str) -> list[str]:
    return re.findall(rf"```{language}\n(.*?)```", text, flags=re.DOTALL)


def _spans(text: str) -> list[str]:
    """Inline code spans (they may wrap a line), outside fenced blocks, whitespace collapsed."""
    prose = re.sub(r"```.*?```", "", text, flags=re.DOTALL)
    return [" ".join(span.split()) for span in re.findall(r"`([^`]+)`", prose)]


def _commands() -> list[tuple[str, str]]:
    """(doc, command) for every ``iamappo ...`` command line or code span in the docs."""
    found = []
    for path, text in TEXT.items():
        lines = [
            part.split(" #")[0].strip()
            for block in _fenced(text, "bash")
            for line in block.replace("\\\n", " ").splitlines()
            for part in line.split("&&")
        ]
        spans = [part.strip() for span in _spans(text) for part in span.split("&&")]
        found += [(_name(path), c) for c in lines + spans if c.startswith("iamappo ")]
    return found


COMMANDS = _commands()


class Refused(Exception):
    """The command line parser refused a command."""


def _parse(tokens: list[str]) -> argparse.Namespace:
    """``tokens`` parsed by the CLI's parser, with nothing required (a doc may show part of a
    command); raises :class:`Refused` with argparse's message instead of exiting."""

    def refuse(message: str) -> None:
        raise Refused(message)

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for p in (parser, *sub.choices.values()):
        p.error = refuse  # type: ignore[method-assign]
        for action in p._actions:
            action.required = False
        for group in p._mutually_exclusive_groups:
            group.required = False
    return parser.parse_args(tokens)


def _resolve(dotted: str) -> object:
    """The object ``dotted`` names: the longest importable module prefix, then attributes."""
    parts = dotted.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj: object = importlib.import_module(".".join(parts[:k]))
        except ModuleNotFoundError:
            continue
        for attr in parts[k:]:
            obj = getattr(obj, attr)
        return obj
    raise ModuleNotFoundError(dotted)


@pytest.mark.parametrize("code", BLOCKS, ids=[f"block{i}" for i in range(len(BLOCKS))])
def test_readme_example_runs(code: str) -> None:
    exec(compile(code, str(README), "exec"), {})


def test_readme_has_examples() -> None:
    assert len(BLOCKS) >= 2


def test_readme_points_to_every_doc() -> None:
    linked = set(re.findall(r"\]\((docs/[^)#]+\.md)\)", TEXT[README]))
    docs = {_name(path) for path in DOCS if path != README}
    assert docs <= linked, f"README links none of {sorted(docs - linked)}"


def test_links_resolve() -> None:
    broken = []
    for path, text in TEXT.items():
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target):
                continue
            file, _, anchor = target.partition("#")
            where = (path.parent / file).resolve() if file else path
            if not where.exists():
                broken.append(f"{_name(path)}: {target}")
            elif anchor and where.suffix == ".md":
                headings = re.findall(r"^#+ (.+)$", where.read_text(), flags=re.MULTILINE)
                slugs = {re.sub(r"[^\w\- ]", "", h.lower()).replace(" ", "-") for h in headings}
                if anchor not in slugs:
                    broken.append(f"{_name(path)}: {target} (no such heading)")
    assert not broken, broken


def test_repository_paths_exist() -> None:
    missing = []
    for path, text in TEXT.items():
        for span in _spans(text):
            for ref in re.findall(r"\b((?:src|docs|benchmarks|tests)/[\w./-]*\w/?)", span):
                if not (ROOT / ref).exists():
                    missing.append(f"{_name(path)}: {ref}")
    assert not missing, missing


def test_no_paths_outside_the_repository() -> None:
    outside = [
        f"{_name(path)}: {m}"
        for path, text in TEXT.items()
        for m in re.findall(r"\.\./[\w./-]+|\bSPEC\b", text)
    ]
    assert not outside, outside


def test_dotted_names_exist() -> None:
    names = {
        (_name(path), m)
        for path, text in TEXT.items()
        for block in [*_spans(text), *_fenced(text, "python")]
        for m in re.findall(
            r"\b((?:iamappo|common|hierarchy|stages|evaluation|pipeline)(?:\.[A-Za-z_]\w*)+)", block
        )
        if m.split(".")[1] not in {"md", "py", "json", "csv", "png", "gif", "safetensors"}
    }
    missing = []
    for doc, name in sorted(names):
        dotted = name if name.startswith("iamappo.") else f"iamappo.{name}"
        try:
            _resolve(dotted)
        except (ImportError, AttributeError) as err:
            missing.append(f"{doc}: {name} ({err})")
    assert not missing, missing


def test_python_examples_import_what_exists() -> None:
    missing = []
    for path, text in TEXT.items():
        for block in _fenced(text, "python"):
            for node in ast.walk(ast.parse(block)):
                if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("iamappo"):
                    for alias in node.names:
                        try:
                            _resolve(f"{node.module}.{alias.name}")
                        except (ImportError, AttributeError):
                            missing.append(f"{_name(path)}: from {node.module} import {alias.name}")
    assert not missing, missing


def test_docs_give_commands() -> None:
    assert len(COMMANDS) >= 20


def _check_sweep_overrides(doc: str, command: str, args: argparse.Namespace) -> None:
    """A sweep's ``key=value`` overrides and ``--grid`` axes fit its preset, as the command
    applies them (:meth:`~iamappo.pipeline.presets.Preset.override`)."""
    try:
        base = preset(args.preset).override(parse_overrides(args.overrides))
        for cell in grid_cells(args.grid):
            base.override(cell.overrides)
    except ConfigError as err:
        pytest.fail(f"{doc}: {command!r}: {err}")


@pytest.mark.parametrize(("doc", "command"), COMMANDS, ids=[c for _, c in COMMANDS])
def test_command_is_current(doc: str, command: str) -> None:
    """Each command parses as a current one (no deprecated alias or option spelling), and its
    overrides load into the command's config."""
    if SYNOPSIS.search(command):
        pytest.skip("a usage synopsis")
    tokens = shlex.split(command)
    try:
        args = _parse(tokens[1:])
    except Refused as err:
        pytest.fail(f"{doc}: {command!r}: {err}")
    assert args.used == args.name, f"{doc}: {command!r}: {args.used!r} is now {args.name!r}"
    old = [spelled for dest, _, spelled, _ in args.renamed if getattr(args, dest) is not None]
    assert not old, f"{doc}: {command!r}: deprecated spelling {old}"
    name = args.name
    if name == "sweep":
        _check_sweep_overrides(doc, command, args)
        return
    overrides = [t for t in tokens[2:] if "=" in t and not t.startswith("-")]
    if overrides:
        assert name in CONFIGS, f"{doc}: {command!r}: {name} takes no overrides"
        load_config(CONFIGS[name], None, overrides)
