"""The import layers of ``iamappo``: every arrow points down, never up or sideways.

Bottom to top: ``common`` < ``env`` < {``hierarchy``, ``mappo``} < ``stages`` < ``evaluation`` <
``pipeline`` < ``cli`` (``iamappo/cli.py`` and ``iamappo/__main__.py``). ``hierarchy`` and
``mappo`` share a floor and must not import each other (MAPPO takes a division rule as any
callable ``env -> pattern [B, N]``). A module may import its own layer and any layer below.
``iamappo/__init__.py`` imports nothing from the package, so every module may import it.

Every import counts: at module level, inside functions, under ``TYPE_CHECKING``, relative ones
and ``importlib.import_module("iamappo....")`` with a literal name. A new folder or top-level
module must be given a layer here before any module in it passes.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable
from pathlib import Path

import pytest

import iamappo

ROOT = "iamappo"
LAYERS: dict[str, tuple[int, str]] = {
    "common": (0, "common"),
    "env": (1, "env"),
    "hierarchy": (2, "hierarchy"),
    "mappo": (2, "mappo"),
    "stages": (3, "stages"),
    "evaluation": (4, "evaluation"),
    "pipeline": (5, "pipeline"),
    "cli": (6, "cli"),
    "__main__": (6, "cli"),
}
"""Second component of a module name -> (floor, layer). Layers on one floor are independent."""

Import = tuple[str, str, int]
"""(importing module, imported module, line)."""


def layer_of(module: str) -> tuple[int, str] | None:
    """(floor, layer) of an ``iamappo`` module; ``(-1, "root")`` for the package itself and its
    own attributes (``__version__``); None for a module in no layer."""
    parts = module.split(".")
    if parts == [ROOT] or (parts[1].startswith("__") and parts[1] != "__main__"):
        return (-1, "root")
    return LAYERS.get(parts[1])


def violations(imports: Iterable[Import]) -> list[str]:
    """One line per import of an ``iamappo`` module that points up or sideways, or that involves
    a module in no layer; imports of other packages are ignored."""
    found = []
    for importer, imported, line in imports:
        if imported != ROOT and not imported.startswith(ROOT + "."):
            continue
        where = f"{importer} (line {line}) imports {imported}"
        if importer == ROOT:
            found.append(f"{where}: iamappo/__init__.py must import nothing from the package")
            continue
        low, high = layer_of(imported), layer_of(importer)
        if low is None or high is None:
            nameless = importer if high is None else imported
            found.append(f"{where}: {nameless} is in no layer; add its folder to LAYERS")
        elif low[0] > high[0]:
            found.append(f"{where}: upward, {high[1]} -> {low[1]}")
        elif low[0] == high[0] and low[1] != high[1]:
            found.append(f"{where}: sideways, {high[1]} -> {low[1]} (independent layers)")
    return found


def module_name(path: Path, package_dir: Path) -> str:
    """Dotted module name of ``path`` inside the package at ``package_dir``."""
    parts = [ROOT, *path.relative_to(package_dir).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(source: str, module: str, is_package: bool, known: set[str]) -> list[Import]:
    """Every module ``source`` (the text of ``module``) imports, wherever the statement is.

    ``from a import b`` counts as importing ``a.b`` when that is a module in ``known``, else
    ``a``; relative imports are resolved against ``module`` (a package if ``is_package``).
    """
    package = module if is_package else module.rpartition(".")[0]
    out: list[Import] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(module, alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in node.names:
                full = f"{base}.{alias.name}"
                out.append((module, full if full in known else base, node.lineno))
        elif (
            isinstance(node, ast.Call)
            and _called_name(node.func) in ("import_module", "__import__")
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            out.append((module, node.args[0].value, node.lineno))
    return out


def _called_name(func: ast.expr) -> str | None:
    if isinstance(func, ast.Name):
        return func.id
    return func.attr if isinstance(func, ast.Attribute) else None


def package_imports(package_dir: Path) -> list[Import]:
    """Every import in every module of the package at ``package_dir``."""
    files = sorted(package_dir.rglob("*.py"))
    known = {module_name(f, package_dir) for f in files}
    out: list[Import] = []
    for f in files:
        name = module_name(f, package_dir)
        out += imports_of(f.read_text(encoding="utf-8"), name, f.name == "__init__.py", known)
    return out


PACKAGE_DIR = Path(iamappo.__file__).parent


def test_imports_point_down_only() -> None:
    found = violations(package_imports(PACKAGE_DIR))
    assert not found, "imports against the layers:\n" + "\n".join(found)


def test_every_module_has_a_layer() -> None:
    names = {module_name(f, PACKAGE_DIR) for f in PACKAGE_DIR.rglob("*.py")}
    assert [n for n in sorted(names) if layer_of(n) is None] == []


def test_the_walk_sees_the_package() -> None:
    edges = {(a, b) for a, b, _ in package_imports(PACKAGE_DIR)}
    assert ("iamappo.env.core", "iamappo.env.config") in edges
    assert ("iamappo.hierarchy.rules", "iamappo.hierarchy.comm") in edges  # from pkg import mod
    assert ("iamappo.__main__", "iamappo.cli") in edges


# ---- the checker itself, on synthetic imports ----
@pytest.mark.parametrize(
    ("importer", "imported", "why"),
    [
        ("iamappo.env.fma", "iamappo.hierarchy.rules", "upward, env -> hierarchy"),
        ("iamappo.common.run", "iamappo.env", "upward, common -> env"),
        ("iamappo.mappo.trainer", "iamappo.hierarchy.rules", "sideways, mappo -> hierarchy"),
        ("iamappo.hierarchy.rollout", "iamappo.mappo.config", "sideways, hierarchy -> mappo"),
        ("iamappo.stages.teacher", "iamappo.evaluation.methods", "upward, stages -> evaluation"),
        ("iamappo.evaluation.report", "iamappo.pipeline.presets", "upward"),
        ("iamappo.pipeline.reproduce", "iamappo.cli", "upward, pipeline -> cli"),
        ("iamappo", "iamappo.env", "must import nothing"),
        ("iamappo.extras.tool", "iamappo.env", "iamappo.extras.tool is in no layer"),
        ("iamappo.stages.teacher", "iamappo.extras", "iamappo.extras is in no layer"),
    ],
)
def test_the_checker_flags_a_wrong_arrow(importer: str, imported: str, why: str) -> None:
    (found,) = violations([(importer, imported, 7)])
    assert found.startswith(f"{importer} (line 7) imports {imported}: ") and why in found


def test_the_checker_allows_downward_and_same_layer_arrows() -> None:
    fine = [
        ("iamappo.env.core", "iamappo.env.config"),
        ("iamappo.env.config", "iamappo.common.errors"),
        ("iamappo.hierarchy.rules", "iamappo.env.core"),
        ("iamappo.mappo.trainer", "iamappo.common.run"),
        ("iamappo.stages.finetune", "iamappo.hierarchy.rules"),
        ("iamappo.stages.finetune", "iamappo.mappo.trainer"),
        ("iamappo.stages.imitate", "iamappo.stages.distill"),
        ("iamappo.evaluation.report", "iamappo.stages"),
        ("iamappo.pipeline.reproduce", "iamappo.evaluation.report"),
        ("iamappo.cli", "iamappo.pipeline.presets"),
        ("iamappo.__main__", "iamappo.cli"),
        ("iamappo.cli", "iamappo"),
        ("iamappo.cli", "iamappo.__version__"),
        ("iamappo.env.core", "torch"),
        ("iamappo", "importlib.metadata"),
    ]
    assert violations([(a, b, 1) for a, b in fine]) == []


def test_imports_are_found_wherever_they_are_written() -> None:
    source = """
from __future__ import annotations
from typing import TYPE_CHECKING
import iamappo.common.errors
from iamappo import env
from . import rules
from ..mappo.config import MAPPOConfig
if TYPE_CHECKING:
    from iamappo.stages.teacher import TeacherConfig
def lazy():
    import importlib
    from iamappo.evaluation import methods
    return importlib.import_module("iamappo.pipeline.presets")
class Lazy:
    def method(self):
        from .pettingzoo import FMAParallelEnv
"""
    known = {"iamappo.env", "iamappo.hierarchy.rules", "iamappo.evaluation.methods"}
    found = imports_of(source, "iamappo.hierarchy.rollout", False, known)
    imported = sorted(b for _, b, _ in found if b.startswith("iamappo"))
    assert imported == [
        "iamappo.common.errors",
        "iamappo.env",
        "iamappo.evaluation.methods",
        "iamappo.hierarchy.pettingzoo",
        "iamappo.hierarchy.rules",
        "iamappo.mappo.config",
        "iamappo.pipeline.presets",
        "iamappo.stages.teacher",
    ]
    flagged = violations(found)
    assert len(flagged) == 4  # mappo (sideways), stages, evaluation, pipeline (upward)
    assert all(f.startswith("iamappo.hierarchy.rollout (line ") for f in flagged)


def test_relative_imports_resolve_from_a_package_init() -> None:
    found = imports_of("from .core import step\nfrom . import fma\n", "iamappo.env", True, set())
    assert [b for _, b, _ in found] == ["iamappo.env.core", "iamappo.env"]
