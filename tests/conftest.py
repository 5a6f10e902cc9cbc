"""Shared fixtures, and each pytest-xdist worker on CPUs of its own."""

import os

import pytest
import torch

from iamappo.pipeline.presets import usable_cpus


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_auto_num_workers(config: pytest.Config) -> int | None:
    """``-n logical`` and ``-n auto``: one worker per CPU this process may use (psutil, which
    pytest-xdist asks first, counts every CPU of the machine); None leaves
    ``PYTEST_XDIST_AUTO_NUM_WORKERS`` to pytest-xdist."""
    if "PYTEST_XDIST_AUTO_NUM_WORKERS" in os.environ:
        return None
    return usable_cpus()


def _own_cpus() -> None:
    """Under pytest-xdist (``-n``), pin worker k of K to every K-th CPU from the k-th, with as
    many torch threads: the processes it starts (a pipeline's stages, a sweep's Ray instance)
    inherit those CPUs and size their threads by them (``usable_cpus``), so that no two
    workers' threads share a CPU. Two torch processes whose threads share CPUs run many times
    slower. A worker that replaces a crashed one (gw2 of two) takes the CPUs of its index
    modulo K."""
    worker, count = (
        os.environ.get("PYTEST_XDIST_WORKER"),
        os.environ.get("PYTEST_XDIST_WORKER_COUNT"),
    )
    if worker is None or count is None or not hasattr(os, "sched_setaffinity"):
        return
    cpus = sorted(os.sched_getaffinity(0))
    n = int(count)
    own = cpus[int(worker.removeprefix("gw")) % n :: n]
    if not own:
        return  # more workers than CPUs: no CPU of one's own to give
    os.sched_setaffinity(0, own)
    torch.set_num_threads(len(own))


_own_cpus()


@pytest.fixture(scope="module")
def one_thread():
    """Tiny networks train several times faster on one thread, more so on a loaded machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
