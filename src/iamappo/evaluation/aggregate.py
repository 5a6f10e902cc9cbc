"""Results over seeds, judged the way RL results are judged: IQM, stratified bootstrap, P(X > Y).

Input: a sweep directory (``iamappo sweep`` writes it; :func:`find_cells` reads it): per cell of
overrides, one reproduce run per seed, each with its ``evaluate`` stage. Per cell and method the
per-seed value of every metric of the evaluation (one number per seed: its mean over the
evaluation episodes) is aggregated over seeds with rliable:

- the mean and the interquartile mean (IQM, 25 % trimmed) with stratified-bootstrap 95 % CIs;
- for every claim that compares two methods (:data:`~iamappo.evaluation.report.PAIR_CLAIMS`,
  RAN worst, communication, R_at rising), the probability of improvement P(X > Y) with its CI,
  the number of seeds on which the claim holds alone, and a verdict: a claim holds when the
  aggregate ordering holds (IQM) and the CI of P(X > Y) lies above 0.5.

Scores are "higher is better" throughout (R is a sum of penalties; for communication X is half
of CE's or LF's bits and Y the decentralised method's). Evaluation mode: the seeds' own
(``metrics.json`` ``actions``: the mean action, or sampled), the same for every seed of a cell.
The bootstrap is seeded, so an aggregate is reproducible.

Writes ``aggregate.json`` (schema ``iamappo-aggregate`` version 2, :func:`validate_aggregate`;
documented in docs/evaluation.md), ``aggregate.md`` and PNGs (Fig. 3 with CIs over seeds,
learning curves as median and IQR bands over seeds).
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from iamappo.common.artifact import read_artifact
from iamappo.common.errors import CheckpointError, ConfigError
from iamappo.common.files import write_atomic
from iamappo.common.runlog import read_csv
from iamappo.env.core import EVENTS, TERMS
from iamappo.evaluation.evaluate import GROUP_FIELDS, read_metrics
from iamappo.evaluation.methods import METHODS, PAPER_METHODS, Artifacts
from iamappo.evaluation.plots import smooth
from iamappo.evaluation.report import ACTION_WORDS, PAIR_CLAIMS, RAN_WORST, r_at_trend

INSTALL = (
    "pip install 'iamappo[sweep]' (in a checkout: pip install -c constraints-cpu.txt -e '.[sweep]')"
)
SCHEMA = "iamappo-aggregate"
SCHEMA_VERSION = 2
SWEEP_FILE = "sweep.json"
REPS = 5000
"""Bootstrap replications (rliable's default is 50,000; 5,000 puts the CI bounds within about
0.01 of it on five seeds, at a tenth of the time)."""
METRICS = (
    "R_per_episode",
    "R_per_step",
    *TERMS,
    *EVENTS,
    "comm_overall_kB",
    "formation_ok",
    "split_share",
    "R_at_per_split_step",
)
"""The per-method metrics aggregated over seeds; also :data:`GROUP_FIELDS` (the held groups'
spread) where every seed's ``metrics.json`` has them."""
CURVES = {
    "teacher8": ("episode/R",),
    "teacher4": ("episode/R",),
    "distill": ("holdout/mse",),
    "imitate": ("agreement/heldout",),
    "finetune_ce": ("episode/R", "episode/R_at"),
    "finetune_il": ("episode/R", "episode/R_at"),
}
"""Learning curves drawn as bands over seeds, per stage."""


@dataclasses.dataclass(frozen=True)
class Cell:
    """One cell of a sweep: its overrides and its run directory per seed."""

    name: str
    overrides: dict[str, Any]
    runs: dict[int, Path]  # seed -> reproduce run root


def find_cells(sweep_dir: str | Path) -> list[Cell]:
    """The cells of a sweep directory, from its ``sweep.json``.

    A directory without one is read as a single cell whose runs are its ``seed-S`` folders.
    """
    root = Path(sweep_dir)
    spec_path = root / SWEEP_FILE
    if spec_path.is_file():
        try:
            spec = json.loads(spec_path.read_text(encoding="utf-8"))
            return [
                Cell(
                    c["name"],
                    dict(c["overrides"]),
                    {int(s): root / c["dir"] / f"seed-{s}" for s in spec["seeds"]},
                )
                for c in spec["cells"]
            ]
        except (ValueError, KeyError, TypeError) as err:
            raise CheckpointError(f"{spec_path} is not a valid sweep record ({err})") from err
    seeds = sorted(int(p.name.removeprefix("seed-")) for p in root.glob("seed-*") if p.is_dir())
    if not seeds:
        raise ConfigError(
            f"{root} holds no sweep: expected {SWEEP_FILE} or seed-S run directories "
            "(run `iamappo sweep` first)"
        )
    return [Cell("default", {}, {s: root / f"seed-{s}" for s in seeds})]


def _rliable() -> tuple[Any, Any]:
    try:
        from rliable import library, metrics
    except ImportError as err:
        raise ConfigError(f"aggregating over seeds needs rliable: {INSTALL}") from err
    return library, metrics


class _Bootstrap:
    """rliable's stratified bootstrap, reproducible: rliable draws its resamples from numpy's
    global generator (its ``random_state`` does not reach them), so the global state is seeded
    for the life of this object and restored by :meth:`close`."""

    def __init__(self, reps: int, seed: int) -> None:
        self.library, self.metrics = _rliable()
        self.reps = reps
        self.saved = np.random.get_state()
        np.random.seed(seed)
        self.random = np.random.RandomState(seed)

    def close(self) -> None:
        np.random.set_state(self.saved)

    def iqm_and_mean(self, scores: np.ndarray, names: Sequence[str]) -> dict[str, dict[str, Any]]:
        """Per column of ``scores [seeds, metrics]``: IQM and mean with their 95 % CIs.

        One stratified bootstrap: each column is resampled over seeds on its own.
        """
        k = scores.shape[1]

        def aggregates(x: np.ndarray) -> np.ndarray:
            return np.concatenate([_trim_mean(x, axis=0), x.mean(axis=0)])

        with warnings.catch_warnings():  # arch deprecates random_state, which rliable passes
            warnings.simplefilter("ignore", FutureWarning)
            point, ci = self.library.get_interval_estimates(
                {"x": scores}, aggregates, reps=self.reps, random_state=self.random
            )
        p, (lo, hi) = point["x"], ci["x"]
        return {
            name: {
                "iqm": float(p[j]),
                "iqm_ci95": [float(lo[j]), float(hi[j])],
                "mean": float(p[k + j]),
                "mean_ci95": [float(lo[k + j]), float(hi[k + j])],
            }
            for j, name in enumerate(names)
        }

    def improvement(self, x: np.ndarray, y: np.ndarray) -> tuple[float, list[float]]:
        """P(X > Y) of ``x, y [seeds, 1]`` and its 95 % CI."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            point, ci = self.library.get_interval_estimates(
                {"p": (x, y)},
                probability_of_improvement,
                reps=self.reps,
                random_state=self.random,
            )
        lo, hi = ci["p"].reshape(-1)[:2]
        return float(point["p"]), [float(lo), float(hi)]


def _claim(
    boot: _Bootstrap,
    text: str,
    pairs: Sequence[tuple[np.ndarray, np.ndarray]],
    per_seed: Callable[[int], bool],
    seeds: int,
    numbers: str,
) -> dict[str, Any]:
    """A claim that X beats Y for every (x, y) in ``pairs`` (all must hold)."""
    tests = []
    for x, y in pairs:
        poi, ci = boot.improvement(x, y)
        ordered = bool(_iqm(x) > _iqm(y))
        tests.append({"poi": poi, "poi_ci95": ci, "ordering_holds": ordered})
    weakest = min(tests, key=lambda t: t["poi_ci95"][0])
    ordered = all(t["ordering_holds"] for t in tests)
    return {
        "text": text,
        "poi": weakest["poi"],
        "poi_ci95": weakest["poi_ci95"],
        "ordering_holds": ordered,
        "holds": ordered and weakest["poi_ci95"][0] > 0.5,
        "seeds_holding": sum(per_seed(k) for k in range(seeds)),
        "seeds": seeds,
        "numbers": numbers,
    }


def improvement(
    x: np.ndarray, y: np.ndarray, reps: int = REPS, seed: int = 0
) -> tuple[float, list[float]]:
    """P(X > Y) of the per-seed scores ``x [n, 1]`` and ``y [m, 1]`` with its 95 % CI, as the
    report's claims compute it (stratified bootstrap of ``reps`` resamples, seeded)."""
    boot = _Bootstrap(reps, seed)
    try:
        return boot.improvement(x, y)
    finally:
        boot.close()


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) of ``x [n, 1]`` and ``y [m, 1]`` (one task): the share of pairs with x > y, ties
    counting half. It equals rliable's Mann-Whitney form (``metrics.probability_of_improvement``,
    tested) and is vectorised, which makes the bootstrap about ten times faster."""
    a, b = x[:, 0][:, None], y[:, 0][None, :]
    return float(np.mean((a > b) + 0.5 * (a == b)))


def _iqm(x: np.ndarray) -> float:
    return float(_trim_mean(x, axis=None))


def _trim_mean(x: np.ndarray, axis: int | None) -> np.ndarray:
    """The interquartile mean (25 % cut from each end), rliable's IQM, along ``axis``."""
    from scipy.stats import trim_mean  # rliable's own dependency, installed with it

    return trim_mean(x, 0.25, axis=axis)


def _current_metrics(run: Path) -> dict[str, Any]:
    """The evaluation of a run, if it evaluated the artifacts the run holds now (an evaluation
    whose upstream stage was since replaced or broken is refused: CheckpointError). Its record
    names each artifact by the field it filled (AT's and IA's pi_s: ``select_ce``'s and
    ``select_il``'s where the run has them; :meth:`Artifacts.in_run`)."""
    record = read_artifact(run / "evaluate")
    held = Artifacts.in_run(run).given()
    for name, identity in record.upstream.items():
        where = held.get(name) or run / name
        if read_artifact(where).identity() != identity:
            raise CheckpointError(f"{run / 'evaluate'} evaluated another {name} than {where}")
    return read_metrics(run / "evaluate")


def aggregate_cell(cell: Cell, reps: int = REPS, seed: int = 0) -> dict[str, Any]:
    """Every metric and claim of one cell over its seeds (the ``cells`` entry of
    ``aggregate.json``). Seeds whose evaluation is missing, or evaluated artifacts the run no
    longer holds, are listed under ``missing_seeds``, not guessed."""
    boot = _Bootstrap(reps, seed)
    try:
        return _aggregate_cell(cell, boot)
    finally:
        boot.close()


def _aggregate_cell(cell: Cell, boot: _Bootstrap) -> dict[str, Any]:
    docs, missing = {}, []
    for s, run in sorted(cell.runs.items()):
        try:
            docs[s] = _current_metrics(run)
        except CheckpointError:
            missing.append(s)
    if len(docs) < 2:
        raise ConfigError(
            f"cell {cell.name!r}: {len(docs)} seed(s) evaluated ({sorted(docs)}); aggregating "
            "over seeds needs at least 2 (finish the sweep first)"
        )
    seeds = sorted(docs)
    actions = {d["actions"] for d in docs.values()}
    if len(actions) > 1:
        raise ConfigError(
            f"cell {cell.name!r}: its seeds were evaluated with different actions {sorted(actions)}"
            "; evaluate every seed the same way"
        )
    names = [n for n in METHODS if all(n in d["methods"] for d in docs.values())]
    rows = [d["methods"][n] for d in docs.values() for n in names]
    metrics = METRICS + tuple(g for g in GROUP_FIELDS if all(g in row for row in rows))

    def scores(name: str, metric: str) -> np.ndarray:
        return np.array([[docs[s]["methods"][name][metric]] for s in seeds], dtype=np.float64)

    methods = {
        n: boot.iqm_and_mean(np.hstack([scores(n, m) for m in metrics]), metrics) for n in names
    }
    per_seed = {n: {str(s): docs[s]["methods"][n]["R_per_episode"] for s in seeds} for n in names}
    r = {n: scores(n, "R_per_episode") for n in names}
    claims = []
    paper = [n for n in PAPER_METHODS if n in r]
    if "RAN" in r and len(paper) > 1:
        others = [n for n in paper if n != "RAN"]
        claims.append(
            _claim(
                boot,
                RAN_WORST,
                [(r[n], r["RAN"]) for n in others],
                lambda k: all(r[n][k, 0] > r["RAN"][k, 0] for n in others),
                len(seeds),
                ", ".join(f"{n} {methods[n]['R_per_episode']['iqm']:.1f}" for n in paper),
            )
        )
    for pair in PAIR_CLAIMS:
        if pair.a not in r or pair.b not in r:
            continue
        a, b = r[pair.a], pair.margin() * r[pair.b]
        numbers = f"IQM {pair.a} {_iqm(r[pair.a]):.1f}, {pair.b} {_iqm(r[pair.b]):.1f}"
        if pair.margin() != 1.0:
            numbers += f" (x {pair.margin():g}: {_iqm(b):.1f})"
        claims.append(
            _claim(
                boot,
                pair.text,
                [(a, b)],
                lambda k, a=a, b=b, pair=pair: pair.holds_for(a[k, 0], b[k, 0] / pair.margin()),
                len(seeds),
                numbers,
            )
        )
    comm = {n: scores(n, "comm_overall_kB") for n in names}
    for name in ("IL", "IA"):
        if not {name, "CE", "LF"} <= set(comm):
            continue
        half = [0.5 * comm["CE"], 0.5 * comm["LF"]]
        claims.append(
            _claim(
                boot,
                f"{name}-MAPPO communication well under half of CE and LF",
                [(h, comm[name]) for h in half],
                lambda k, name=name, half=half: all(h[k, 0] > comm[name][k, 0] for h in half),
                len(seeds),
                f"IQM {name} {_iqm(comm[name]):.2f} kB, CE {_iqm(comm['CE']):.2f}, "
                f"LF {_iqm(comm['LF']):.2f}",
            )
        )
    for run, label in (("finetune_ce", "CE"), ("finetune_il", "IL")):
        trends = [r_at_trend(cell.runs[s] / run / "metrics.csv") for s in seeds]
        start, end = (np.array([[t[i]] for t in trends]) for i in (0, 1))
        claims.append(
            _claim(
                boot,
                f"R_at improves during fine-tuning under {label} (Fig. 4b)",
                [(end, start)],
                lambda k, start=start, end=end: bool(end[k, 0] > start[k, 0]),
                len(seeds),
                f"IQM first 20 % {_iqm(start):.1f}, last 20 % {_iqm(end):.1f}",
            )
        )
    return {
        "name": cell.name,
        "overrides": cell.overrides,
        "seeds": seeds,
        "missing_seeds": missing,
        "episodes": docs[seeds[0]]["episodes"],
        "actions": actions.pop(),
        "methods": methods,
        "per_seed": per_seed,
        "claims": claims,
        "bars": bars({n: {m: scores(n, m)[:, 0] for m in BAR_METRICS} for n in names}),
    }


BAR_METRICS = ("R_per_episode", "formation_ok", "out_of_area")
"""The per-seed metrics :func:`bars` reads."""


def bars(per_seed: Mapping[str, Mapping[str, np.ndarray]]) -> list[dict[str, Any]]:
    """The bars that are not comparisons, from each method's per-seed ``BAR_METRICS``:

    - well-formed: IA-MAPPO has R_f = 0 on at least 80 % of steps in the median seed;
    - AT- and IA-MAPPO are out of the area on at most 1 agent-step per episode, median seed;
    - no collapsed seed: every seed's CE-MAPPO penalty is within 2x of the median seed's.

    Each is ``{"text", "holds", "numbers"}``; a bar whose method is missing is left out.
    """
    out = []

    def values(name: str, metric: str) -> str:
        return ", ".join(f"{v:.2f}" for v in per_seed[name][metric])

    if "IA" in per_seed:
        ok = float(np.median(per_seed["IA"]["formation_ok"]))
        out.append(
            {
                "text": "Well-formed: IA-MAPPO has R_f = 0 on >= 80 % of steps (median seed)",
                "holds": ok >= 0.8,
                "numbers": f"median {ok:.1%}; per seed {values('IA', 'formation_ok')}",
            }
        )
    for name in ("AT", "IA"):
        if name in per_seed:
            out_of_area = float(np.median(per_seed[name]["out_of_area"]))
            out.append(
                {
                    "text": f"{name}-MAPPO out of the area on <= 1 agent-step per episode "
                    "(median seed)",
                    "holds": out_of_area <= 1.0,
                    "numbers": f"median {out_of_area:.2f}; per seed {values(name, 'out_of_area')}",
                }
            )
    if "CE" in per_seed:
        r = per_seed["CE"]["R_per_episode"]
        median = float(np.median(r))
        worst = float(r.min())
        out.append(
            {
                "text": "No collapsed seed: every seed's CE-MAPPO penalty within 2x of the "
                "median seed's",
                "holds": worst >= 2 * median,
                "numbers": f"median {median:.1f}, worst {worst:.1f}",
            }
        )
    return out


def aggregate(
    sweep_dir: str | Path, out_dir: str | Path | None = None, reps: int = REPS, seed: int = 0
) -> Path:
    """Aggregate every cell of a sweep; write ``aggregate.json``, ``aggregate.md`` and the
    figures into ``out_dir`` (default ``sweep_dir/aggregate``); return that directory."""
    root = Path(sweep_dir)
    out = Path(out_dir) if out_dir is not None else root / "aggregate"
    cells = find_cells(root)
    summaries = {c.name: aggregate_cell(c, reps, seed) for c in cells}
    modes = sorted({summary["actions"] for summary in summaries.values()})
    doc = {
        "schema": SCHEMA,
        "version": SCHEMA_VERSION,
        "eval_mode": "; ".join(ACTION_WORDS[m] for m in modes),
        "reps": reps,
        "bootstrap_seed": seed,
        "cells": summaries,
    }
    validate_aggregate(doc)
    out.mkdir(parents=True, exist_ok=True)
    figures = {}
    for cell in cells:
        summary = doc["cells"][cell.name]
        figures[cell.name] = [
            plot_iqm(summary, out / f"fig3_iqm_{cell.name}.png"),
            plot_bands(cell, out / f"curves_{cell.name}.png"),
        ]
    write_atomic(out / "aggregate.json", (json.dumps(doc, indent=2) + "\n").encode())
    write_atomic(out / "aggregate.md", aggregate_markdown(doc, figures).encode())
    return out


# ---- schema ----
def validate_aggregate(doc: Any) -> None:
    """Check an ``aggregate.json`` document; ValueError naming the offending key."""

    def expect(ok: bool, key: str, problem: str) -> None:
        if not ok:
            raise ValueError(f"aggregate.json: {key} {problem}")

    def interval(x: Any, key: str) -> None:
        expect(
            isinstance(x, list) and len(x) == 2 and all(_finite(v) for v in x) and x[0] <= x[1],
            key,
            "must be [low, high] with low <= high",
        )

    expect(isinstance(doc, dict), "document", "must be an object")
    for key in ("schema", "version", "eval_mode", "reps", "bootstrap_seed", "cells"):
        expect(key in doc, key, "is missing")
    expect(doc["schema"] == SCHEMA, "schema", f"must be {SCHEMA!r}")
    expect(doc["version"] == SCHEMA_VERSION, "version", f"must be {SCHEMA_VERSION}")
    expect(isinstance(doc["cells"], dict) and doc["cells"], "cells", "must be a non-empty object")
    for name, cell in doc["cells"].items():
        at = f"cells.{name}"
        for key in ("seeds", "missing_seeds", "episodes", "methods", "per_seed", "claims", "bars"):
            expect(key in cell, f"{at}.{key}", "is missing")
        for k, bar in enumerate(cell["bars"]):
            where = f"{at}.bars[{k}]"
            expect(isinstance(bar, dict), where, "must be an object")
            for key, kind in (("text", str), ("holds", bool), ("numbers", str)):
                expect(
                    isinstance(bar.get(key), kind), f"{where}.{key}", f"must be a {kind.__name__}"
                )
        expect(len(cell["seeds"]) >= 2, f"{at}.seeds", "must list at least 2 seeds")
        for method, metrics in cell["methods"].items():
            expect(method in METHODS, f"{at}.methods.{method}", "is not a method")
            present = [g for g in GROUP_FIELDS if g in metrics]
            for metric in (*METRICS, *present):
                row = metrics.get(metric)
                expect(isinstance(row, dict), f"{at}.methods.{method}.{metric}", "is missing")
                for stat in ("iqm", "mean"):
                    expect(_finite(row.get(stat)), f"{at}.methods.{method}.{metric}.{stat}", "")
                    interval(row.get(f"{stat}_ci95"), f"{at}.methods.{method}.{metric}.{stat}_ci95")
        for k, claim in enumerate(cell["claims"]):
            where = f"{at}.claims[{k}]"
            for key in ("text", "poi", "poi_ci95", "ordering_holds", "holds", "seeds_holding"):
                expect(key in claim, f"{where}.{key}", "is missing")
            expect(0 <= claim["poi"] <= 1, f"{where}.poi", "must be in [0, 1]")
            interval(claim["poi_ci95"], f"{where}.poi_ci95")
            expect(
                0 <= claim["seeds_holding"] <= len(cell["seeds"]),
                f"{where}.seeds_holding",
                "must be between 0 and the number of seeds",
            )


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


# ---- figures and markdown ----
def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def plot_iqm(cell: Mapping[str, Any], out: Path) -> Path:
    """Fig. 3 over seeds: each method's IQM of R per step with its 95 % bootstrap CI."""
    names = list(cell["methods"])
    rows = [cell["methods"][n]["R_per_step"] for n in names]
    iqm = np.array([row["iqm"] for row in rows])
    ci = np.array([row["iqm_ci95"] for row in rows])
    fig = _figure(7.2, 3.8)
    ax = fig.add_subplot(1, 1, 1)
    ax.bar(names, iqm, yerr=[iqm - ci[:, 0], ci[:, 1] - iqm], capsize=4, color="#4c72b0")
    ax.set_ylabel("IQM of average R(t) per step")
    ax.set_title(f"{len(cell['seeds'])} seeds, stratified-bootstrap 95 % CI (higher is better)")
    ax.tick_params(axis="x", labelsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out)
    return out


def plot_bands(cell: Cell, out: Path, window: int = 10) -> Path:
    """Learning curves of every stage as the median and IQR over seeds (trailing mean over
    ``window`` logged rows first); the number of seeds is in each legend."""
    panels = [(stage, column) for stage, columns in CURVES.items() for column in columns]
    fig = _figure(3.6 * len(panels), 3.2)
    for k, (stage, column) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        curves, xs = [], None
        for run in cell.runs.values():
            path = run / stage / "metrics.csv"
            if not path.is_file():
                continue
            table = read_csv(path)
            if column not in table:
                continue
            curves.append(smooth(table[column], window))
            x = table.get("env_steps", table["step"])
            xs = x if xs is None or len(x) < len(xs) else xs
        if curves and xs is not None:
            n = min(len(c) for c in curves)
            data = np.array([c[:n] for c in curves])
            with warnings.catch_warnings():  # rows before any episode ended are NaN on every seed
                warnings.simplefilter("ignore", RuntimeWarning)
                q25, median, q75 = np.nanpercentile(data, [25, 50, 75], axis=0)
            ax.plot(xs[:n], median, lw=1.6, label=f"median of {len(curves)} seeds")
            ax.fill_between(xs[:n], q25, q75, alpha=0.3, label="IQR")
            ax.legend(fontsize=7)
        ax.set_title(f"{stage}: {column}", fontsize=9)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out)
    return out


def aggregate_markdown(doc: Mapping[str, Any], figures: Mapping[str, Sequence[Path]]) -> str:
    """``aggregate.md``: per cell the claims with their verdicts, the per-method table over
    seeds, the per-seed table and the figures."""
    word = {True: "holds", False: "**does not hold**"}
    lines = [
        "# Results over seeds",
        "",
        f"Evaluation: {doc['eval_mode']}; R is a sum of penalties, higher is better. Intervals: "
        f"stratified bootstrap over seeds (rliable, {doc['reps']} replications, seed "
        f"{doc['bootstrap_seed']}). A claim holds when the IQM ordering holds and the 95 % CI "
        "of P(X > Y) lies above 0.5.",
    ]
    for name, cell in doc["cells"].items():
        seeds = cell["seeds"]
        lines += ["", f"## Cell `{name}`", ""]
        if cell["overrides"]:
            lines.append(
                "Overrides: " + ", ".join(f"`{k}={v}`" for k, v in cell["overrides"].items())
            )
            lines.append("")
        lines.append(
            f"{len(seeds)} seeds ({', '.join(map(str, seeds))}), {cell['episodes']} evaluation "
            "episodes each"
            + (f"; missing: {cell['missing_seeds']}" if cell["missing_seeds"] else "")
        )
        lines += [
            "",
            "| claim | ours | P(X > Y) [95 % CI] | seeds alone | verdict |",
            "|---|---|---|---|---|",
        ]
        for c in cell["claims"]:
            lo, hi = c["poi_ci95"]
            lines.append(
                f"| {c['text']} | {c['numbers']} | {c['poi']:.2f} [{lo:.2f}, {hi:.2f}] | "
                f"{c['seeds_holding']}/{c['seeds']} | {word[c['holds']]} |"
            )
        if cell["bars"]:
            lines += ["", "| bar | ours | verdict |", "|---|---|---|"]
            lines += [
                f"| {b['text']} | {b['numbers']} | {word[b['holds']]} |" for b in cell["bars"]
            ]
        lines += [
            "",
            "| method | R/episode IQM [95 % CI] | mean [95 % CI] | collisions IQM "
            "| out of area IQM | switches IQM | R_f = 0 IQM | R_f = 0 with a point IQM "
            "| group spread IQM | split IQM | R_at per split step IQM | kB/episode IQM |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for method, m in cell["methods"].items():
            r = m["R_per_episode"]
            cells = [
                f"{r['iqm']:.1f} [{r['iqm_ci95'][0]:.1f}, {r['iqm_ci95'][1]:.1f}]",
                f"{r['mean']:.1f} [{r['mean_ci95'][0]:.1f}, {r['mean_ci95'][1]:.1f}]",
                *(f"{m[k]['iqm']:.2f}" for k in ("collisions", "out_of_area", "switches")),
                f"{m['formation_ok']['iqm']:.0%}",
                *(
                    format(m[k]["iqm"], spec) if k in m else "—"
                    for k, spec in (("formation_ok_collapsed", ".0%"), ("group_spread", ".2f"))
                ),
                f"{m['split_share']['iqm']:.0%}",
                f"{m['R_at_per_split_step']['iqm']:.2f}",
                f"{m['comm_overall_kB']['iqm']:.2f}",
            ]
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
        lines += ["", "R per episode on each seed:", ""]
        lines.append("| method | " + " | ".join(f"seed {s}" for s in seeds) + " |")
        lines.append("|---" * (len(seeds) + 1) + "|")
        for method, values in cell["per_seed"].items():
            lines.append(
                f"| {method} | " + " | ".join(f"{values[str(s)]:.1f}" for s in seeds) + " |"
            )
        lines.append("")
        lines += [f"![{p.stem}]({p.name})" for p in figures.get(name, [])]
    return "\n".join(lines) + "\n"
