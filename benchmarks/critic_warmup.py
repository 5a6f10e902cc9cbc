"""How fast does fine-tuning's critic learn? A critic-only run from a reproduce run's student.

Fine-tuning starts its critic from scratch under pi_s. This runs the ``paper`` preset's AT
fine-tuning (``finetune_ce``) from ``RUN/distill`` with the actor held at pi_s for every
iteration but the last (``mappo.critic_warmup``), the learning rates held constant, and prints
the critic's explained variance of the returns, averaged over each window of 5 iterations,
for each critic learning rate and value clip asked for. One torch thread.

    python benchmarks/critic_warmup.py --run runs/sweep-paper/seed-2 --critic-lr 5e-4 2e-3
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch

from iamappo.common.runlog import read_csv
from iamappo.pipeline.presets import preset
from iamappo.stages import finetune

WINDOW = 5


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="a reproduce run's directory")
    parser.add_argument("--iterations", type=int, default=30, help="critic-only iterations")
    parser.add_argument("--critic-lr", type=float, nargs="+", default=[5e-4])
    parser.add_argument("--value-clip", type=float, nargs="+", default=[0.2])
    args = parser.parse_args()
    torch.set_num_threads(1)
    base = preset("paper").finetune_ce
    steps = base.mappo.steps_per_iteration
    windows = range(0, args.iterations, WINDOW)
    print(
        f"explained variance over iterations {', '.join(f'{a + 1}-{a + WINDOW}' for a in windows)}"
    )
    for lr in args.critic_lr:
        for clip in args.value_clip:
            mappo = base.mappo.replace(
                total_env_steps=steps * (args.iterations + 1),
                critic_warmup=args.iterations,
                critic_lr=lr,
                value_clip=clip,
                lr_schedule="constant",
            )
            config = base.replace(mappo=mappo, select_every=0)
            with tempfile.TemporaryDirectory() as out:
                finetune.train(config, args.run / "distill", out, progress=False)
                ev = read_csv(Path(out) / "metrics.csv")["value/explained_variance"]
            means = [sum(w) / len(w) for w in (ev[a : a + WINDOW] for a in windows)]
            print(f"critic_lr {lr:g}, value_clip {clip:g}: " + ", ".join(f"{m:.2f}" for m in means))


if __name__ == "__main__":
    main()
