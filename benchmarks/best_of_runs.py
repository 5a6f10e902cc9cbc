"""How far can a pick among fine-tunings go? Every AT and IA policy measured on one set of students.

Reads every evaluation document (``metrics*.json``) under ``--results`` whose student (the
distill artifact's sha256) is the one ``--reference`` evaluated on that seed, and keeps each
distinct AT policy (AT's weights) and IA policy (IA's weights with its pi_f). Per seed it prints
how many there are and the best R; then, over the seeds, P(X > Y) of each seed's best AT against
the scripted controller under the central rule, with the claim's 95 % CI (rliable's stratified
bootstrap, as the report computes it), and the best share of well-formed steps (R_f = 0) of AT
and of IA in the median seed. "Best" is picked on the evaluation episodes themselves, which no
method can do: an upper bound on what any pick among these runs could score, not a result.

    python benchmarks/best_of_runs.py --results docs/results \
        --reference docs/results/v2-pick2-2026-12-25
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path
from typing import Any

import numpy as np

from iamappo.evaluation.aggregate import improvement

WEIGHTS = "weights.safetensors"


def _sha(doc: dict[str, Any], stage: str) -> str | None:
    artifact = doc["artifacts"].get(stage)  # None: the document has no such stage
    return None if artifact is None else artifact["files"][WEIGHTS]


def policies(results: Path, reference: Path) -> dict[int, dict[str, dict[str, dict[str, Any]]]]:
    """Per seed S of ``reference``'s documents (``metrics_seedS.json``): ``{"AT": {key: figures},
    "IA": {...}, "Scripted-CE": {...}}``, every distinct policy evaluated on S's student and on
    S's evaluation episodes."""
    students, found, seeds = {}, {}, {}
    for path in sorted(reference.glob("metrics_seed*.json")):
        doc = json.loads(path.read_text())
        seeds[doc["seed"]] = int(path.stem.removeprefix("metrics_seed"))
        students[doc["seed"]] = _sha(doc, "distill")
        found[seeds[doc["seed"]]] = {"AT": {}, "IA": {}, "Scripted-CE": {}}
    if not students:
        raise SystemExit(f"--reference {reference}: no metrics_seedS.json in it")
    for path in sorted(results.rglob("metrics*.json")):
        doc = json.loads(path.read_text())
        if doc.get("schema") != "iamappo-metrics" or "distill" not in doc.get("artifacts", {}):
            continue
        episodes, methods = doc["seed"], doc["methods"]
        if students.get(episodes) != _sha(doc, "distill") or "AT" not in methods:
            continue
        seed = seeds[episodes]
        keys = {
            "AT": _sha(doc, "finetune_ce"),
            "IA": (_sha(doc, "finetune_il"), _sha(doc, "imitate")),
            "Scripted-CE": "scripted",
        }
        for name, key in keys.items():
            if name in methods and None not in (key if isinstance(key, tuple) else (key,)):
                found[seed][name].setdefault(str(key), methods[name] | {"source": str(path)})
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("docs/results"))
    parser.add_argument("--reference", type=Path, required=True, help="a sweep's raw documents")
    parser.add_argument("--reps", type=int, default=5000, help="bootstrap resamples")
    args = parser.parse_args()
    found = policies(args.results, args.reference)
    seeds = sorted(found)
    best = {name: [] for name in ("AT", "IA")}
    formed = {name: [] for name in ("AT", "IA")}
    scripted = []
    print("| seed | AT runs | best AT | IA runs | best IA | Scripted-CE |")
    print("|---|---:|---:|---:|---:|---:|")
    for seed in seeds:
        runs = found[seed]
        for name in best:
            scores = [m["R_per_episode"] for m in runs[name].values()]
            best[name].append(max(scores))
            formed[name].append(max(m["formation_ok"] for m in runs[name].values()))
        scripted.append(next(iter(runs["Scripted-CE"].values()))["R_per_episode"])
        print(
            f"| {seed} | {len(runs['AT'])} | {best['AT'][-1]:.1f} | {len(runs['IA'])} "
            f"| {best['IA'][-1]:.1f} | {scripted[-1]:.1f} |"
        )
    x, y = np.array(best["AT"])[:, None], np.array(scripted)[:, None]
    poi, (lo, hi) = improvement(x, y, reps=args.reps)
    print(f"\nP(best AT > Scripted-CE) {poi:.2f} [{lo:.2f}, {hi:.2f}] (the claim: CI above 0.5)")
    for name in formed:
        shares = ", ".join(f"{s:.0%}" for s in formed[name])
        median = statistics.median(formed[name])
        print(f"best well-formed share of {name}, per seed: {shares}; median seed {median:.0%}")


if __name__ == "__main__":
    main()
