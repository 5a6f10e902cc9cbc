"""How a pipeline starts its stages' processes, without importing torch (so that the command
line can start the fork server before it imports torch itself)."""

from __future__ import annotations

import multiprocessing
import multiprocessing.context
import multiprocessing.forkserver
import sys

PRELOAD = ("iamappo.pipeline.reproduce", "torch._dynamo", "torch.utils.tensorboard")
"""What the stage processes' fork server imports once: torch and every stage, and what torch
imports only when a stage first needs it: ``torch._dynamo``, on the first optimiser's
construction (about 4 s), and TensorBoard's writer."""


def stage_context() -> multiprocessing.context.BaseContext:
    """How :class:`~iamappo.pipeline.reproduce.Pipeline` starts a stage's process side by side:
    forked from a server that has imported :data:`PRELOAD` once, where the OS has one (Linux,
    where it is tested, and macOS), so that each stage starts in a fresh process without
    importing torch again (about 7 s a stage on a 2-core VM; docs/benchmarks.md); spawned,
    importing everything, where not (Windows). The server only imports and draws nothing, and
    every stage seeds torch before it draws (tested: a stage makes the same weights either
    way). The stages get the environment the server started with: set ``os.environ`` before
    the first stage (or :func:`start_stage_server`), not after."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(list(PRELOAD))
    return context


def start_stage_server() -> None:
    """Start :func:`stage_context`'s fork server now, if it has one, so that it imports
    :data:`PRELOAD` while this process does other work; the first stage then need not wait."""
    if stage_context().get_start_method() == "forkserver":
        multiprocessing.forkserver.ensure_running()


def worker_context() -> multiprocessing.context.BaseContext:
    """How a process that has imported torch starts its helpers (the evaluation's workers, the
    report's GIF; :func:`~iamappo.evaluation.evaluate.evaluate_methods`): forked on Linux, where
    a fork starts at once with every import done and each helper runs one torch thread, so it
    never enters the OpenMP pool it was forked from (as PyTorch's own data-loader workers do);
    else :func:`stage_context`'s. A stage process cannot reuse the pipeline's fork server: it
    would start a server of its own, importing :data:`PRELOAD` again (two workers answered
    after 0.06 s forked, 4.0 s spawned and 5.7 s from a new fork server, inside a stage process
    on a 2-core VM; docs/benchmarks.md, "Evaluation in worker processes"). Python 3.12 and
    newer warn (DeprecationWarning) when a process that runs threads forks."""
    if sys.platform.startswith("linux"):
        return multiprocessing.get_context("fork")
    return stage_context()
