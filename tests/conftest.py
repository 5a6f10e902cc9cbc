"""Shared fixtures, and each pytest-xdist worker on CPUs of its own."""

import os

import pytest
import torch


def _own_cpus() -> None:
    """Under pytest-xdist (``-n``), pin worker k of K to every K-th CPU from the k-th, with as
    many torch threads: the processes it starts (a pipeline's stages, a sweep's Ray tasks)
    inherit those CPUs and size their threads by them, so that no two workers' threads share
    a core. Two torch processes whose threads share cores run many times slower."""
    worker, count = (
        os.environ.get("PYTEST_XDIST_WORKER"),
        os.environ.get("PYTEST_XDIST_WORKER_COUNT"),
    )
    if worker is None or count is None or not hasattr(os, "sched_setaffinity"):
        return
    cpus = sorted(os.sched_getaffinity(0))
    k, n = int(worker.removeprefix("gw")), int(count)
    if n > len(cpus):
        return  # more workers than CPUs: no CPU of one's own to give
    own = cpus[k::n]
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
