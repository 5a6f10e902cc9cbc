"""Aggregation over seeds against hand-computed numbers on synthetic per-seed evaluations."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("rliable")

from iamappo.common.artifact import write_artifact
from iamappo.env.config import FMAConfig
from iamappo.evaluation import aggregate as aggregate_module
from iamappo.evaluation.aggregate import (
    Cell,
    aggregate,
    aggregate_cell,
    aggregate_markdown,
    bars,
    find_cells,
    improvement,
    probability_of_improvement,
    validate_aggregate,
)
from iamappo.evaluation.evaluate import (
    GROUP_FIELDS,
    EvaluationResult,
    MethodResult,
    validate_metrics,
    write,
)
from iamappo.evaluation.methods import METHODS
from iamappo.hierarchy import comm

ENV = FMAConfig(episode_length=10)
# R per episode of each method on seeds 0..4 (the same on every episode of a seed)
R = {
    "RAN": [-900.0, -950.0, -1000.0, -800.0, -5000.0],
    "CE": [-100.0, -120.0, -90.0, -110.0, -400.0],
    "AT": [-80.0, -100.0, -70.0, -95.0, -300.0],
    "LF": [-150.0, -160.0, -140.0, -155.0, -600.0],
    "IL": [-200.0, -210.0, -190.0, -205.0, -700.0],
    "IA": [-105.0, -125.0, -95.0, -112.0, -420.0],
    "Scripted-CE": [-20.0, -25.0, -18.0, -22.0, -30.0],
    "Scripted-IL": [-300.0, -100.0, -250.0, -90.0, -260.0],
}
SEEDS = [0, 1, 2, 3, 4]


def evaluation(seed: int, distill: dict) -> EvaluationResult:
    episodes = 4
    results = {}
    for name, values in R.items():
        returns = torch.zeros(episodes, 5, dtype=torch.float64)
        returns[:, 0] = values[seed]
        events = torch.full((episodes, 4), float(seed), dtype=torch.float64)
        kb = {"IL": 4.0, "IA": 4.5, "LF": 11.0}.get(name, 14.6) * comm.BITS_PER_KB
        bits = comm.Bits(torch.zeros(episodes, dtype=torch.float64), torch.full((episodes,), kb))
        shares = torch.full((episodes, 4), 0.5, dtype=torch.float64)
        # 20 held group-steps per episode, spread 0.1 (seed + 1) each, 10 of them collapsed
        groups = torch.tensor([[20.0, 2.0 * (seed + 1), 10.0]] * episodes, dtype=torch.float64)
        results[name] = MethodResult(
            METHODS[name], returns, events, bits, ENV.episode_length, 0.1, shares, groups
        )
    artifacts = {"distill": distill, "imitate": None, "finetune_ce": None, "finetune_il": None}
    return EvaluationResult(episodes, 12345 + seed, ENV, artifacts, results, {})


def r_at_log(path: Path, values: list[float]) -> None:
    path.mkdir(parents=True, exist_ok=True)
    rows = ["step,env_steps,episode/R_at,episode/R"]
    rows += [f"{k + 1},{(k + 1) * 100},{v},{v}" for k, v in enumerate(values)]
    (path / "metrics.csv").write_text("\n".join(rows) + "\n")


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("sweep")
    for seed in SEEDS:
        run = root / f"seed-{seed}"
        distill = write_artifact(
            run / "distill",
            stage="distill",
            kind="actor",
            files={"x": b"x"},
            config={},
            upstream={},
        )
        write(evaluation(seed, distill.identity()), run / "evaluate")
        # R_at rises on seeds 0-3 under CE, falls on every seed under IL
        rising = seed < 4
        r_at_log(run / "finetune_ce", [-50.0] * 5 + ([-10.0] if rising else [-90.0]) * 5)
        r_at_log(run / "finetune_il", [-10.0] * 5 + [-60.0] * 5)
    return root


def scores(name: str) -> np.ndarray:
    return np.array(R[name]).reshape(-1, 1)


def test_iqm_and_mean_are_those_of_the_per_seed_values(sweep_dir: Path) -> None:
    (cell,) = find_cells(sweep_dir)
    out = aggregate_cell(cell, reps=500)
    ran = out["methods"]["RAN"]["R_per_episode"]
    # IQM of five values drops the lowest and the highest: mean(-1000, -950, -900)
    assert ran["iqm"] == pytest.approx(-950.0)
    assert ran["mean"] == pytest.approx(sum(R["RAN"]) / 5)
    for method in R:
        row = out["methods"][method]["R_per_episode"]
        assert row["iqm_ci95"][0] <= row["iqm"] <= row["iqm_ci95"][1], method
        assert min(R[method]) <= row["iqm_ci95"][0] and row["iqm_ci95"][1] <= max(R[method])
    assert out["per_seed"]["CE"] == {str(s): R["CE"][s] for s in SEEDS}
    assert out["methods"]["IL"]["comm_overall_kB"]["iqm"] == pytest.approx(4.0)


def test_the_group_figures_are_aggregated_where_every_seed_has_them(
    sweep_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (cell,) = find_cells(sweep_dir)
    out = aggregate_cell(cell, reps=300)
    spread = out["methods"]["IA"]["group_spread"]  # 0.1 .. 0.5 over seeds 0..4
    assert spread["iqm"] == pytest.approx(0.3) and spread["mean"] == pytest.approx(0.3)
    assert out["methods"]["IA"]["collapsed_share"]["iqm"] == pytest.approx(0.5)
    read = aggregate_module._current_metrics

    def version_3_on_seed_4(run: Path) -> dict:
        doc = read(run)
        if run.name == "seed-4":  # evaluated before the group figures existed
            doc = {**doc, "version": 3}
            doc["methods"] = {
                n: {k: v for k, v in m.items() if k not in GROUP_FIELDS}
                for n, m in doc["methods"].items()
            }
            validate_metrics(doc)
        return doc

    monkeypatch.setattr(aggregate_module, "_current_metrics", version_3_on_seed_4)
    out = aggregate_cell(cell, reps=300)
    assert out["seeds"] == SEEDS and "group_spread" not in out["methods"]["IA"]
    doc = {"schema": "iamappo-aggregate", "version": 2, "eval_mode": "", "reps": 300}
    validate_aggregate({**doc, "bootstrap_seed": 0, "cells": {"default": out}})
    text = aggregate_markdown({**doc, "bootstrap_seed": 0, "cells": {"default": out}}, {})
    ia = next(row for row in text.splitlines() if row.startswith("| IA | ") and "[" in row)
    assert ia.split(" | ").count("—") == 2  # R_f = 0 with a point, group spread


def test_the_probability_of_improvement_is_rliables_and_the_hand_count(sweep_dir: Path) -> None:
    from rliable import metrics

    out = aggregate_cell(find_cells(sweep_dir)[0], reps=500)
    claims = {c["text"]: c for c in out["claims"]}
    ce_il = claims["CE-MAPPO beats IL-MAPPO"]
    # CE beats IL on every seed: all 25 pairs of (CE seed, IL seed) but (-400 vs -205 etc.)
    wins = sum(x > y for x in R["CE"] for y in R["IL"]) + 0.5 * sum(
        x == y for x in R["CE"] for y in R["IL"]
    )
    assert ce_il["poi"] == pytest.approx(wins / 25)
    assert ce_il["poi"] == pytest.approx(
        metrics.probability_of_improvement(scores("CE"), scores("IL"))
    )
    assert ce_il["seeds_holding"] == 5
    # IA within 10 % of CE: IA is compared with 1.1 x CE
    within = claims["IA-MAPPO within 10 % of CE-MAPPO"]
    expected = metrics.probability_of_improvement(scores("IA"), 1.1 * scores("CE"))
    assert within["poi"] == pytest.approx(expected)
    assert within["seeds_holding"] == sum(
        ia >= 1.1 * ce for ia, ce in zip(R["IA"], R["CE"], strict=True)
    )


def test_the_vectorised_improvement_equals_rliables() -> None:
    from rliable import metrics

    rng = np.random.default_rng(0)
    for n, m in ((5, 5), (3, 7), (6, 2)):
        x = rng.integers(0, 4, size=(n, 1)).astype(float)  # ties on purpose
        y = rng.integers(0, 4, size=(m, 1)).astype(float)
        expected = metrics.probability_of_improvement(x, y)
        assert probability_of_improvement(x, y) == pytest.approx(expected)
    same = np.array([[1.0], [2.0], [2.0]])
    assert probability_of_improvement(same, same) == 0.5


def test_improvement_is_the_point_and_a_seeded_interval_and_leaves_numpys_generator_alone() -> None:
    x, y = np.array([[0.0], [1.0], [3.0]]), np.array([[2.0], [2.0]])
    np.random.seed(7)
    before = np.random.get_state()[1].copy()
    poi, (lo, hi) = improvement(x, y, reps=500)
    assert np.array_equal(np.random.get_state()[1], before)
    assert poi == probability_of_improvement(x, y) == pytest.approx(1 / 3)  # 2 of 6 pairs win
    assert 0.0 <= lo < poi < hi <= 1.0
    assert improvement(x, y, reps=500) == (poi, [lo, hi])  # seeded: the same draws again


def test_verdicts_follow_the_ordering_and_the_interval(sweep_dir: Path) -> None:
    out = aggregate_cell(find_cells(sweep_dir)[0], reps=500)
    claims = {c["text"]: c for c in out["claims"]}
    for claim in claims.values():
        assert claim["holds"] == (claim["ordering_holds"] and claim["poi_ci95"][0] > 0.5)
    assert claims["RAN-MAPPO is the worst on average R(t)"]["holds"]
    # the scripted controller under the central rule beats every learned method on every seed
    ce_pays = claims["Learning pays: CE beats the scripted controller under the central rule"]
    assert not ce_pays["holds"] and ce_pays["seeds_holding"] == 0
    # R_at rises under CE on 4 of 5 seeds and falls under IL on all
    assert claims["R_at improves during fine-tuning under CE (Fig. 4b)"]["seeds_holding"] == 4
    il = claims["R_at improves during fine-tuning under IL (Fig. 4b)"]
    assert il["seeds_holding"] == 0 and not il["holds"]
    assert claims["IL-MAPPO communication well under half of CE and LF"]["seeds_holding"] == 5


def test_aggregate_writes_a_valid_document_and_the_per_seed_table(sweep_dir: Path) -> None:
    out = aggregate(sweep_dir, reps=300)
    doc = json.loads((out / "aggregate.json").read_text())
    validate_aggregate(doc)
    assert doc["cells"]["default"]["seeds"] == SEEDS
    text = (out / "aggregate.md").read_text()
    assert "| CE | -100.0 | -120.0 | -90.0 | -110.0 | -400.0 |" in text
    assert "seeds alone" in text and "deterministic" in text
    # seed 4's CE (-400) is more than twice the median seed's penalty (-110)
    assert (
        "| No collapsed seed: every seed's CE-MAPPO penalty within 2x of the median seed's | "
        "median -110.0, worst -400.0 | **does not hold** |" in text
    )
    for png in ("fig3_iqm_default.png", "curves_default.png"):
        assert (out / png).stat().st_size > 1000
    again = aggregate(sweep_dir, out_dir=sweep_dir / "again", reps=300)
    assert (again / "aggregate.json").read_text() == (out / "aggregate.json").read_text()


def test_the_bars_read_the_median_seed() -> None:
    def seeds(*values: float) -> np.ndarray:
        return np.array(values, dtype=np.float64)

    per_seed = {
        # IA: R_f = 0 on 70, 80, 81, 90, 95 % of steps -> the median seed has 81 %
        "IA": {
            "R_per_episode": seeds(-1, -1, -1, -1, -1),
            "formation_ok": seeds(0.95, 0.7, 0.81, 0.9, 0.8),
            "out_of_area": seeds(0.0, 0.5, 9.0, 1.0, 30.0),  # median 1.0: holds
        },
        "AT": {
            "R_per_episode": seeds(-1, -1, -1, -1, -1),
            "formation_ok": seeds(0, 0, 0, 0, 0),
            "out_of_area": seeds(0.0, 1.5, 2.0, 1.01, 0.0),  # median 1.01: fails
        },
        # CE: median -100; the worst seed -201 is more than twice the median's penalty
        "CE": {
            "R_per_episode": seeds(-90, -100, -201, -110, -95),
            "formation_ok": seeds(0, 0, 0, 0, 0),
            "out_of_area": seeds(0, 0, 0, 0, 0),
        },
    }
    got = {b["text"].split(":")[0].split(" out")[0]: b for b in bars(per_seed)}
    assert got["Well-formed"]["holds"] is True and "median 81.0%" in got["Well-formed"]["numbers"]
    assert got["IA-MAPPO"]["holds"] is True and got["AT-MAPPO"]["holds"] is False
    assert got["No collapsed seed"]["holds"] is False
    per_seed["CE"]["R_per_episode"][2] = -200.0  # exactly 2x: not collapsed
    assert bars(per_seed)[-1]["holds"] is True
    assert bars({}) == []


def test_a_seed_without_evaluation_is_listed_and_one_seed_is_refused(
    sweep_dir: Path, tmp_path: Path
) -> None:
    runs = {s: sweep_dir / f"seed-{s}" for s in SEEDS} | {9: tmp_path / "seed-9"}
    out = aggregate_cell(Cell("default", {}, runs), reps=200)
    assert out["missing_seeds"] == [9] and out["seeds"] == SEEDS
    with pytest.raises(ValueError, match="at least 2"):
        aggregate_cell(Cell("default", {}, {0: sweep_dir / "seed-0"}), reps=200)


def test_an_evaluation_of_replaced_artifacts_is_left_out(sweep_dir: Path, tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(sweep_dir, copy)
    write_artifact(
        copy / "seed-2" / "distill", stage="distill", kind="actor", files={"x": b"y"}, config={},
        upstream={},
    )  # fmt: skip
    (cell,) = find_cells(copy)
    out = aggregate_cell(cell, reps=200)
    assert out["missing_seeds"] == [2] and out["seeds"] == [0, 1, 3, 4]


def test_the_validator_names_the_key() -> None:
    with pytest.raises(ValueError, match="schema"):
        validate_aggregate({"schema": "x", "version": 1, "eval_mode": "", "reps": 1,
                            "bootstrap_seed": 0, "cells": {}})  # fmt: skip
