"""``iamappo sweep``: one reproduce pipeline per seed (and per grid cell), each stage a Ray task.

Built on Ray core. With no address a new local Ray is started inside the command (no
dashboard; Ray 2.60's token authentication on, its default) and stopped when the sweep ends or
is interrupted (SIGTERM, Ctrl-C); with an address
(``auto``, ``ray://...`` or ``HOST:PORT``) the same command runs on an existing cluster, whose
nodes must see the output directory (a shared filesystem). Stages that do not depend on each
other run side by side (finetune_ce and finetune_ce2 with imitate and finetune_il, the picks
with each other, seeds with seeds); at most
CPUs / ``cpus_per_trial`` pipelines are in flight, taken in order, so an interrupted sweep has
finished its first seeds instead of every seed's teachers. Each task asks Ray for
``cpus_per_trial`` CPUs and sets its torch threads to what Ray gave it, so the CPUs are never
oversubscribed. Every stage is the reproduce pipeline's cached stage, so a sweep run again
re-runs nothing that finished; a failed task is retried once and
then reported with its cell, seed and error while the other seeds finish.

Layout::

    out/
        sweep.json            the sweep: preset, seeds, cells with their overrides
        seed-S/ ...           one reproduce run per seed (no grid), or
        CELL/seed-S/ ...      one per cell and seed (with --grid)
        aggregate/            aggregate.json, aggregate.md, figures (evaluation.aggregate)
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import os
import signal
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

from tqdm import tqdm

from iamappo.common.config import parse_overrides
from iamappo.common.errors import ConfigError
from iamappo.common.files import write_atomic
from iamappo.common.lock import hold
from iamappo.evaluation.aggregate import INSTALL, REPS, SWEEP_FILE, aggregate
from iamappo.pipeline.presets import Preset, preset, usable_cpus
from iamappo.pipeline.reproduce import Pipeline

log = logging.getLogger(__name__)

SCHEMA = "iamappo-sweep"
SCHEMA_VERSION = 1


@dataclasses.dataclass(frozen=True)
class SweepCell:
    """One cell of a sweep: a name, its overrides, and its directory under the sweep root."""

    name: str
    overrides: dict[str, Any]
    dir: str


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """What a sweep did: its aggregate (None for a sweep of one seed, or when a cell has fewer
    than 2 finished seeds), the stages that ran (the others were cached), the failures, and the
    wall time."""

    aggregate: Path | None
    ran: list[tuple[str, int, str]]  # (cell, seed, stage)
    failures: list[Failure]
    seconds: float


@dataclasses.dataclass(frozen=True)
class Failure:
    """A stage that failed after its retry, or was skipped because an upstream stage failed."""

    cell: str
    seed: int
    stage: str
    error: str


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> [0, 1, 2, 3, 4]; ``"0,2,7"`` -> [0, 2, 7]; ranges and lists combine."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            lo, sep, hi = part.strip().partition("-")
            seeds += list(range(int(lo), int(hi) + 1)) if sep else [int(lo)]
    except ValueError as err:
        raise ConfigError(f"--seeds {text!r}: expected e.g. 0-4 or 0,2,7") from err
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds {text!r}: give distinct seeds >= 0, e.g. 0-4")
    return seeds


def grid_cells(grid: Sequence[str]) -> list[SweepCell]:
    """The cells of ``--grid key=v1,v2`` options: the cartesian product of their values.

    No grid is one cell, ``default``, whose runs sit directly under the sweep root.
    """
    if not grid:
        return [SweepCell("default", {}, ".")]
    axes = []
    for option in grid:
        key, sep, values = option.partition("=")
        if not sep or not key or not values:
            raise ConfigError(
                f"--grid {option!r}: expected key=v1,v2, e.g. mappo.actor_lr=3e-4,1e-3"
            )
        texts = values.split(",")
        axes.append([(key, parse_overrides([f"{key}={v}"])[key], v) for v in texts])
    cells = []
    for combo in itertools.product(*axes):
        name = ",".join(f"{key}={text}" for key, _, text in combo)
        cells.append(SweepCell(name, {key: value for key, value, _ in combo}, name))
    return cells


def _ray() -> Any:
    try:
        import ray
    except ImportError as err:
        raise ConfigError(f"iamappo sweep needs Ray: {INSTALL}") from err
    return ray


def _run_stage(root: str, chosen: Preset, stage: str, device: str, *upstream: Any) -> bool:
    """A Ray task: one cached stage of one seed's pipeline; True if it ran (not cached)."""
    import ray
    import torch

    cpus = ray.get_runtime_context().get_assigned_resources().get("CPU", 1.0)
    threads = max(1, int(cpus))
    os.environ["OMP_NUM_THREADS"] = str(threads)
    torch.set_num_threads(threads)
    return Pipeline(root, chosen, progress=False, device=device).run_stage(stage)


def _spec(preset_name: str, seeds: Sequence[int], cells: Sequence[SweepCell]) -> dict[str, Any]:
    return {
        "schema": SCHEMA,
        "version": SCHEMA_VERSION,
        "preset": preset_name,
        "seeds": list(seeds),
        "cells": [dataclasses.asdict(c) for c in cells],
    }


def _claim_directory(out: Path, spec: dict[str, Any]) -> None:
    """Write ``sweep.json``, or check that the one there describes the same sweep."""
    path = out / SWEEP_FILE
    if path.is_file():
        try:
            existing = json.loads(path.read_text(encoding="utf-8"))
        except ValueError as err:
            raise ConfigError(
                f"{path} is not valid JSON ({err}): delete it or use another --out"
            ) from err
        if existing != json.loads(json.dumps(spec)):
            raise ConfigError(
                f"{out} holds another sweep ({path}: preset {existing.get('preset')!r}, seeds "
                f"{existing.get('seeds')}): run that one again, or choose another --out"
            )
        return
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(path, (json.dumps(spec, indent=2) + "\n").encode())


def sweep(
    out: str | Path,
    preset_name: str = "quick",
    seeds: Sequence[int] = (0, 1, 2, 3, 4),
    overrides: Mapping[str, Any] | None = None,
    grid: Sequence[str] = (),
    address: str | None = None,
    cpus_per_trial: int = 1,
    progress: bool = True,
    device: str = "cpu",
    reps: int = REPS,
) -> SweepResult:
    """Run (or resume) one pipeline per cell and seed on Ray, then aggregate over seeds with
    ``reps`` bootstrap replications.

    ``overrides`` are applied to every cell before its own
    (:meth:`~iamappo.pipeline.presets.Preset.override`).
    """
    if (
        isinstance(cpus_per_trial, bool)
        or not isinstance(cpus_per_trial, int)
        or cpus_per_trial < 1
    ):
        raise ConfigError(f"--cpus-per-trial {cpus_per_trial!r}: must be an int >= 1")
    ray = _ray()
    start = time.perf_counter()
    root = Path(out).resolve()
    base = preset(preset_name).override(overrides or {})
    cells = grid_cells(grid)
    plans = {c.name: base.override(c.overrides) for c in cells}  # refuse bad overrides first
    hold(root)  # one sweep writes a sweep directory at a time (LockError at once otherwise)
    _claim_directory(root, _spec(preset_name, seeds, cells) | {"overrides": dict(overrides or {})})
    local = address is None
    if local:
        ray.init(
            address="local",  # a new instance, never a cluster that happens to run here
            num_cpus=usable_cpus(),  # this process's CPUs, not the machine's
            include_dashboard=False,
            log_to_driver=False,
            configure_logging=False,
        )
    else:
        try:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
        except ConnectionError as err:
            raise ConfigError(
                f"--address {address}: cannot connect ({err}); is the cluster up at that "
                "address, and does this shell hold its token (RAY_AUTH_MODE=token and "
                "RAY_AUTH_TOKEN, as the nodes were started with; see docs/sweep.md)?"
            ) from err
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        largest = max(n["Resources"].get("CPU", 0) for n in ray.nodes() if n["Alive"])
        if cpus_per_trial > largest:
            raise ConfigError(
                f"--cpus-per-trial {cpus_per_trial}: no node of the Ray cluster has that many "
                f"CPUs (the largest has {largest:g}); every task would wait forever"
            )
        cpus = sum(n["Resources"].get("CPU", 0) for n in ray.nodes() if n["Alive"])
        window = max(1, int(cpus // cpus_per_trial))
        ran, failures = _schedule(
            ray, root, plans, cells, seeds, cpus_per_trial, progress, device, window
        )
    finally:
        signal.signal(signal.SIGTERM, previous)
        ray.shutdown()
    for f in failures:
        log.warning("cell %s seed %d stage %s: %s", f.cell, f.seed, f.stage, f.error)
    summary: Path | None = None
    if len(seeds) < 2:  # a sweep of one seed runs its pipeline; there is nothing to aggregate
        log.info("one seed: no aggregate (it needs at least 2 seeds)")
        return SweepResult(summary, ran, failures, time.perf_counter() - start)
    try:
        summary = aggregate(root, reps=reps)
    except ConfigError as err:
        if not failures:
            raise
        log.warning("no aggregate: %s", err)
    return SweepResult(summary, ran, failures, time.perf_counter() - start)


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _schedule(
    ray: Any,
    root: Path,
    plans: Mapping[str, Preset],
    cells: Sequence[SweepCell],
    seeds: Sequence[int],
    cpus: int,
    progress: bool,
    device: str,
    window: int,
) -> tuple[list[tuple[str, int, str]], list[Failure]]:
    """Submit every stage of a (cell, seed) pipeline that may run, with the submitted ones of
    its upstream stages as dependencies, at most ``window`` pipelines at a time, seed by seed
    (every cell of a seed before the next seed; the next pipeline starts when one finishes, so
    an interrupted sweep keeps the seeds it finished); wait for all, with one progress bar;
    return the stages that ran and the failures."""
    task = ray.remote(num_cpus=cpus, max_retries=1, retry_exceptions=True)(_run_stage)
    queue = [(cell, seed) for seed in seeds for cell in cells]  # seed by seed
    refs: dict[Any, tuple[str, int, str]] = {}
    left: dict[tuple[str, int], int] = {}  # stages of each submitted pipeline not yet done

    def submit(cell: SweepCell, seed: int, bar: tqdm) -> None:
        """Every stage of one pipeline as a task, but those current with all their upstream
        (:meth:`~iamappo.pipeline.reproduce.Pipeline.current`), which need none."""
        run = root / cell.dir / f"seed-{seed}"
        seeded = plans[cell.name].with_seed(seed)
        here = Pipeline(run, seeded, progress=False, device=device)
        here.mark()
        by_stage: dict[str, Any] = {}
        skipped: set[str] = set()
        for stage, upstream in seeded.graph.items():
            if not any(u in by_stage for u in upstream) and here.current(stage):
                skipped.add(stage)
                bar.update(1)
                continue
            deps = [by_stage[u] for u in upstream if u not in skipped]  # graph: upstream first
            by_stage[stage] = task.remote(str(run), seeded, stage, device, *deps)
            refs[by_stage[stage]] = (cell.name, seed, stage)
        if by_stage:
            left[(cell.name, seed)] = len(by_stage)

    failed: set[tuple[str, int, str]] = set()
    failures: list[Failure] = []
    ran: list[tuple[str, int, str]] = []
    with tqdm(
        total=sum(len(plans[cell.name].stages) for cell, _ in queue),
        disable=not progress,
        desc="sweep",
        unit="stage",
        smoothing=0.1,
    ) as bar:
        while queue or refs:
            while queue and len(left) < window:
                submit(*queue.pop(0), bar)
            if not refs:  # every pipeline submitted was current
                continue
            done, _ = ray.wait(list(refs), num_returns=1)
            cell, seed, stage = refs.pop(done[0])
            try:
                if ray.get(done[0]):
                    ran.append((cell, seed, stage))
            except Exception as err:  # a stage's error, after its retry, or an upstream's
                broken = [u for u in plans[cell].graph[stage] if (cell, seed, u) in failed]
                cause = f"skipped: upstream {broken[0]} failed" if broken else _first_line(err)
                failed.add((cell, seed, stage))
                failures.append(Failure(cell, seed, stage, cause))
            left[(cell, seed)] -= 1
            if left[(cell, seed)] == 0:
                del left[(cell, seed)]
            bar.update(1)
            bar.set_postfix_str(f"{cell} seed {seed} {stage}")
    return ran, failures


def _first_line(err: BaseException) -> str:
    cause = getattr(err, "cause", None) or err
    text = f"{type(cause).__name__}: {cause}"
    return text.strip().splitlines()[0] if text.strip() else type(cause).__name__
