"""What the evaluation stage gains from worker processes: every method, in one process with
``--threads`` torch threads, then in ``--workers`` processes of one thread each (started as
``iamappo reproduce``'s evaluate stage starts them, ``processes.worker_context``), alternated,
with the numbers checked equal to the bit.

    python benchmarks/evaluate_workers.py --episodes 600 --repeats 2
    python benchmarks/evaluate_workers.py --run runs/quick --episodes 200

Each call starts its own workers (forked on Linux), as each evaluate stage does, and their
start is in its time.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from iamappo.evaluation.evaluate import evaluate_methods
from iamappo.evaluation.methods import Artifacts
from iamappo.evaluation.shipped import pretrained_artifacts
from iamappo.pipeline.processes import worker_context


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, help="a reproduce run (default: shipped policies)")
    parser.add_argument("--episodes", type=int, default=600)
    parser.add_argument("--seed", type=int, default=12345)
    parser.add_argument("--threads", type=int, default=2, help="torch threads of one process")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    artifacts = Artifacts.in_run(args.run) if args.run else pretrained_artifacts()
    context = worker_context()
    docs = []
    for repeat in range(args.repeats):
        for workers in (1, args.workers):
            start = time.perf_counter()
            result = evaluate_methods(
                artifacts,
                episodes=args.episodes,
                seed=args.seed,
                workers=workers,
                mp_context=context,
            )
            took = time.perf_counter() - start
            print(
                f"repeat {repeat}, workers {workers}: {len(result.methods)} methods, {took:.1f} s"
            )
            doc = result.to_dict()
            for row in doc["methods"].values():
                row.pop("wall_time_s")
            docs.append(json.dumps(doc, sort_keys=True))
    if len(set(docs)) != 1:
        raise SystemExit("the numbers differ between runs")
    print("every run gave the same metrics to the bit")


if __name__ == "__main__":
    main()
