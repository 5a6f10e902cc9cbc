"""What starting a stage's process costs: the ``smoke`` preset from nothing, side by side.

Its stages take seconds each, so the processes' starts are most of its wall time. Each run is in
a fresh temporary directory, ``--jobs 2``; ``--start`` picks how the stage processes start:
forked from the pipeline's fork server (``iamappo.pipeline.processes.stage_context``, the
default where the OS has one) or spawned, each importing torch and the stages itself.

    python benchmarks/stage_starts.py --start forkserver
    python benchmarks/stage_starts.py --start spawn
"""

from __future__ import annotations

import argparse
import multiprocessing
import tempfile
import time
from pathlib import Path

from iamappo.pipeline import reproduce
from iamappo.pipeline.presets import PRESETS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--start", choices=("forkserver", "spawn"), default="forkserver")
    args = parser.parse_args()
    if args.start == "spawn":
        reproduce.stage_context = lambda: multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory() as scratch:
        start = time.perf_counter()
        pipeline = reproduce.Pipeline(Path(scratch) / "run", PRESETS["smoke"], jobs=2)
        pipeline.run()
        took = time.perf_counter() - start
    print(f"{args.start}: {len(pipeline.ran)} stages in {took:.1f} s")


if __name__ == "__main__":
    main()
