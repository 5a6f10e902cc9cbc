"""How a pipeline starts its stages' processes, without importing torch (so that the command
line can start the fork server before it imports torch itself)."""

from __future__ import annotations

import multiprocessing
import multiprocessing.context
import multiprocessing.forkserver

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
