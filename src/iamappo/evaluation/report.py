"""The report stage: ``report.md`` with the paper's claims, Table III, Fig. 3, Fig. 4a/4b, measured.

Inputs are the ``methods`` of the evaluate stage's ``metrics.json``
(:mod:`iamappo.evaluation.evaluate`: per method ``R_per_episode``, ``R_per_step`` and their CIs,
the terms, the events and ``comm_*_kB`` per episode) and the stages' ``metrics.csv`` logs.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import multiprocessing
import multiprocessing.context
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from iamappo.common.artifact import read_artifact, write_artifact
from iamappo.common.lock import hold
from iamappo.common.runlog import read_csv
from iamappo.env.core import EVENTS, TERMS
from iamappo.evaluation.evaluate import init_worker, read_metrics
from iamappo.evaluation.methods import METHODS, PAPER_METHODS, Artifacts
from iamappo.evaluation.plots import CURVES, plot_curves, stage_of
from iamappo.evaluation.render import render_method
from iamappo.hierarchy.comm import BITS_PER_KB, PAPER_TABLE_III, Bits, table_iii

STAGE = "report"
ACTION_WORDS = {
    "mean": "deterministic actions (each learned policy's mean)",
    "sampled": "sampled actions (each learned policy's Gaussian)",
}
"""How the report names the evaluation's ``actions``."""
Summary = Mapping[str, float]
PAPER_SHARES = {"IL": (0.341, 0.440), "IA": (0.392, 0.506)}
"""The paper's IL/IA communication as fractions of CE's and LF's (its section IV-A). The claim
"well under half" is checked strictly; the paper's own IA is 50.6 % of LF."""


@dataclasses.dataclass(frozen=True)
class PairClaim:
    """A claim that compares method ``a`` with method ``b`` on R per episode (higher is better).

    ``relation``: ``better`` (a > b), ``at_least`` (a >= b) or ``within_10`` (a's penalty at
    most 1.1 times b's: a >= 1.1 b, R being <= 0).
    """

    text: str
    a: str
    b: str
    relation: str

    def margin(self) -> float:
        """The factor b's scores are scaled by before comparing (1.1 for ``within_10``)."""
        return 1.1 if self.relation == "within_10" else 1.0

    def holds_for(self, a: float, b: float) -> bool:
        """The claim on two numbers (one seed's, or two aggregates)."""
        b = self.margin() * b
        return bool(a > b if self.relation == "better" else a >= b)


RAN_WORST = "RAN-MAPPO is the worst on average R(t)"
PAIR_CLAIMS = (
    PairClaim("CE-MAPPO beats IL-MAPPO", "CE", "IL", "better"),
    PairClaim("AT-MAPPO >= CE-MAPPO", "AT", "CE", "at_least"),
    PairClaim("IA-MAPPO within 10 % of CE-MAPPO", "IA", "CE", "within_10"),
    PairClaim(
        "Learning pays: CE beats the scripted controller under the central rule",
        "CE",
        "Scripted-CE",
        "better",
    ),
    PairClaim(
        "Learning pays: AT beats the scripted controller under the central rule",
        "AT",
        "Scripted-CE",
        "better",
    ),
    PairClaim(
        "Learning pays: IL beats the scripted controller under the same pi_f",
        "IL",
        "Scripted-IL",
        "better",
    ),
    PairClaim(
        "Learning pays: IA beats the scripted controller under the same pi_f",
        "IA",
        "Scripted-IL",
        "better",
    ),
    PairClaim(
        "What imitation adds: IL beats the central rule at each agent's own estimate of beta "
        "(Local, no network)",
        "IL",
        "Local",
        "better",
    ),
)
"""The paper's claims (and the learning-pays claims) that compare two methods."""


@dataclasses.dataclass(frozen=True)
class Claim:
    """One of the paper's claims, checked on our numbers."""

    text: str
    holds: bool | None  # None: not measurable here (a method missing)
    numbers: str


def r_at_trend(
    metrics_csv: str | Path, fraction: float = 0.2, column: str = "episode/R_at"
) -> tuple[float, float]:
    """Mean of ``column`` (R_at unless told) over the first and the last ``fraction`` of the
    logged episodes."""
    values = [v for v in read_csv(metrics_csv)[column] if math.isfinite(v)]
    if not values:
        raise ValueError(f"{metrics_csv}: no finished episodes logged")
    k = max(1, int(len(values) * fraction))
    return sum(values[:k]) / k, sum(values[-k:]) / k


def check_claims(
    methods: Mapping[str, Summary], r_at: Mapping[str, tuple[float, float]]
) -> list[Claim]:
    """The paper's claims (its section IV; docs/results.md lists them) on per-method summaries.

    ``r_at``: per fine-tuning run (``"CE"``, ``"IL"``), R_at at the start and end of training.
    R is a penalty (negative), so "within 10 %" compares the penalties: |R_IA| <= 1.1 |R_CE|.
    """

    def r(name: str) -> float | None:
        return methods[name]["R_per_episode"] if name in methods else None

    def fmt(*names: str) -> str:
        return ", ".join(f"{n} {r(n):.1f}" for n in names if r(n) is not None)

    claims = []
    present = [n for n in PAPER_METHODS if n in methods]
    worst = min(present, key=lambda n: methods[n]["R_per_episode"]) if present else None
    claims.append(
        Claim(
            RAN_WORST,
            None if "RAN" not in methods else worst == "RAN",
            ", ".join(f"{n} {methods[n]['R_per_episode']:.1f}" for n in present),
        )
    )
    for pair in PAIR_CLAIMS:
        a, b = pair.a, pair.b
        ok = None if r(a) is None or r(b) is None else pair.holds_for(r(a), r(b))
        claims.append(Claim(pair.text, ok, fmt(a, b)))
    for name in ("IL", "IA"):
        if name in methods and "CE" in methods and "LF" in methods:
            ce, lf = methods["CE"]["comm_overall_kB"], methods["LF"]["comm_overall_kB"]
            kb = methods[name]["comm_overall_kB"]
            ok = kb < 0.5 * ce and kb < 0.5 * lf
            ce_share, lf_share = PAPER_SHARES[name]
            numbers = (
                f"{name} {kb:.2f} kB = {kb / ce:.1%} of CE, {kb / lf:.1%} of LF "
                f"(paper {ce_share:.1%} of CE, {lf_share:.1%} of LF)"
            )
        else:
            ok, numbers = None, "a method is missing"
        claims.append(
            Claim(f"{name}-MAPPO communication well under half of CE and LF", ok, numbers)
        )
    for run, (start, end) in r_at.items():
        claims.append(
            Claim(
                f"R_at improves during fine-tuning under {run} (Fig. 4b)",
                end > start,
                f"first 20 % of logged iterations {start:.1f}, last 20 % {end:.1f}",
            )
        )
    return claims


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def plot_returns(methods: Mapping[str, Summary], out: str | Path) -> Path:
    """Fig. 3: average R(t) per step of each method, with 95 % CIs."""
    names = list(methods)
    fig = _figure(6.4, 3.6)
    ax = fig.add_subplot(1, 1, 1)
    means = [methods[n]["R_per_step"] for n in names]
    errors = [methods[n]["R_per_step_ci95"] for n in names]
    ax.bar(names, means, yerr=errors, capsize=4, color="#4c72b0")
    ax.set_ylabel("average R(t) per step")
    ax.set_title("Average reward of each method (95 % CI)")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out)
    return Path(out)


def plot_events(methods: Mapping[str, Summary], out: str | Path) -> Path:
    """Fig. 4a: event counts per episode of each method."""
    names = list(methods)
    fig = _figure(4.0 * len(EVENTS), 3.4)
    for k, event in enumerate(EVENTS):
        ax = fig.add_subplot(1, len(EVENTS), k + 1)
        ax.bar(names, [methods[n][event] for n in names], color=f"C{k}")
        ax.set_title(f"{event} per episode", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out)
    return Path(out)


def plot_r_at_parts(methods: Mapping[str, Summary], out: str | Path) -> Path:
    """R_at's parts per method: the share of steps split and R_at per split step (their
    product times T is R_at per episode), beside the share of steps well-formed (R_f = 0)."""
    names = list(methods)
    fig = _figure(12.0, 3.4)
    panels = (
        ("split_share", "share of steps split"),
        ("R_at_per_split_step", "R_at per split step"),
        ("formation_ok", "share of steps with R_f = 0"),
    )
    for k, (key, title) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        ax.bar(names, [methods[n][key] for n in names], color=f"C{k + 4}")
        ax.set_title(title, fontsize=10)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out)
    return Path(out)


def communication_markdown(methods: Mapping[str, Summary]) -> str:
    """Table III: our per-episode communication (kB) of each method beside the paper's."""
    rows = []
    for name, m in methods.items():
        bits = Bits(m["comm_up_kB"] * BITS_PER_KB, m["comm_down_kB"] * BITS_PER_KB)
        paper = METHODS[name].paper_row if name in METHODS else None
        rows.append((name, paper if paper in PAPER_TABLE_III else None, bits))
    return table_iii(rows)


def methods_markdown(methods: Mapping[str, Summary]) -> str:
    """Per-method R (± 95 % CI), terms and events per episode, the share of steps well-formed
    (R_f = 0) and how much of it has a collapsed group, the held groups' spread, the share of
    steps split, and R_at per split step. An evaluation from before the group figures shows —
    for them."""
    keys = (*TERMS, *EVENTS)
    head = (
        "| method | R per episode | R per step | "
        + " | ".join(keys)
        + " | R_f = 0 | R_f = 0 with a point | group spread | split | R_at per split step |"
    )
    lines = [head, "|---" * (8 + len(keys)) + "|"]
    for name, m in methods.items():
        cells = [
            f"{m['R_per_episode']:.1f} ± {m['R_per_episode_ci95']:.1f}",
            f"{m['R_per_step']:.3f} ± {m['R_per_step_ci95']:.3f}",
            *(f"{m[k]:.1f}" for k in keys),
            f"{m['formation_ok']:.0%}",
            *(
                format(m[k], spec) if k in m else "—"
                for k, spec in (("formation_ok_collapsed", ".0%"), ("group_spread", ".2f"))
            ),
            f"{m['split_share']:.0%}",
            f"{m['R_at_per_split_step']:.2f}",
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def claims_markdown(claims: Sequence[Claim]) -> str:
    word = {True: "holds", False: "**does not hold**", None: "not measured"}
    lines = ["| claim | ours | verdict |", "|---|---|---|"]
    lines += [f"| {c.text} | {c.numbers} | {word[c.holds]} |" for c in claims]
    return "\n".join(lines)


def report_config(preset: str, gif_seed: int) -> dict[str, Any]:
    """What a report's record binds: the preset's name and the seed of its GIF's episodes."""
    return {"preset": preset, "gif_seed": gif_seed}


def write_report(
    root: str | Path,
    out_dir: str | Path,
    config: Mapping[str, Any],
    device: str = "cpu",
    mp_context: multiprocessing.context.BaseContext | None = None,
) -> Path:
    """``report.md``, its PNGs and GIF, from the stages of a reproduce run under ``root``.

    Reads ``root/evaluate`` (metrics, checked against its record), the ``metrics.csv`` of every
    training stage, and renders an IA-MAPPO episode; writes everything into ``out_dir`` with the
    stage's record last. ``config`` is :func:`report_config`'s. With ``mp_context`` (a
    ``multiprocessing`` context) the episode is rendered in a process of it, of one torch
    thread, while this one plots (the same GIF: the episodes are seeded and IA acts with its
    mean action); with None, here after the plots. Takes the lock of ``out_dir`` first, until
    the process exits (LockError if another process writes there).
    """
    root, out = Path(root), Path(out_dir)
    hold(out)
    doc = read_metrics(root / "evaluate")
    methods = doc["methods"]
    seed = config["gif_seed"]
    render = functools.partial(
        render_method, Artifacts.in_run(root), "IA", out / "episode_IA.gif", seed, device=device
    )
    if mp_context is None:
        images, curves = _plots(root, out, methods)
        gif = render()
    else:
        with concurrent.futures.ProcessPoolExecutor(
            1, mp_context, init_worker, (os.getpid(),)
        ) as pool:
            rendering = pool.submit(render)
            images, curves = _plots(root, out, methods)
            gif = rendering.result()
    r_at = {
        "CE": r_at_trend(root / "finetune_ce" / "metrics.csv"),
        "IL": r_at_trend(root / "finetune_il" / "metrics.csv"),
    }
    if gif.reunited:
        shown = (
            "of those whose swarm splits and is re-united afterwards, the one well-formed "
            "(every group within φ_f of its template, R_f = 0) on the most steps"
        )
    elif gif.split:
        shown = "none re-unites after a split; this is the first whose swarm splits"
    else:
        shown = "no swarm splits; this is the first"
    text = REPORT.format(
        preset=config["preset"],
        episodes=doc["episodes"],
        seed=doc["seed"],
        actions=ACTION_WORDS[doc["actions"]],
        claims=claims_markdown(check_claims(methods, r_at)),
        table_iii=communication_markdown(methods),
        methods=methods_markdown(methods),
        curves="\n".join(curves),
        gif=gif.gif.name,
        shown=shown,
        env_index=gif.env_index,
        gif_seed=seed,
        formed=gif.formed,
    )
    files = {p.name: p.read_bytes() for p in (*images, gif.gif)}
    write_artifact(
        out,
        stage=STAGE,
        kind="report",
        files={"report.md": text.encode(), **files},
        config=config,
        upstream={name: read_artifact(root / name).identity() for name in READS},
    )
    return out


CURVE_STAGES = ("teacher8", "teacher4", "distill", "imitate")
"""The stages whose learning curves the report plots, beside the fine-tunings' Fig. 4b."""

READS = (*CURVE_STAGES, "finetune_ce", "finetune_il", "evaluate")
"""Every stage directory of a run whose files the report reads; its record binds each one's
identity, so that a stage changed behind an unchanged evaluation (IA's fine-tuning, where IA
keeps AT's pi_s) makes the report stale."""


def _plots(root: Path, out: Path, methods: Mapping[str, Summary]) -> tuple[list[Path], list[str]]:
    """The report's PNGs, written into ``out``, and the Markdown lines of the stages' curves."""
    images = [
        plot_returns(methods, out / "fig3_returns.png"),
        plot_events(methods, out / "fig4a_events.png"),
        plot_r_at_parts(methods, out / "fig4c_r_at_parts.png"),
        plot_curves(
            {"AT (under CE)": root / "finetune_ce", "IA (under IL)": root / "finetune_il"},
            out / "fig4b_r_at.png",
            ["episode/R_at", "episode/R"],
        ),
    ]
    curves = []
    for name in CURVE_STAGES:
        png = out / f"curves_{name}.png"
        images.append(plot_curves({name: root / name}, png, CURVES[stage_of(root / name)]))
        curves.append(f"![{name}]({png.name})")
    return images, curves


REPORT = """# IA-MAPPO reproduction — preset `{preset}`

{episodes} evaluation episodes per method, the same seeded episodes for every method (seed
{seed}), {actions}. R(t) is a sum of penalties (≤ 0): higher is better.

## The paper's claims

{claims}

## Average reward (Fig. 3)

![Fig. 3](fig3_returns.png)

{methods}

"R_f = 0": the share of steps on which every group is within φ_f of its template (the swarm is
well-formed). R_f does not see a group gathered into one point, within φ_f of a template no
larger than φ_f (the F4): "R_f = 0 with a point" is the share of steps well-formed while some
held group is collapsed (its spread under 0.5), and "group spread" is the held groups' mean
spread, their members' mean distance from their centre over the template's circumradius (1 on
the template, 0 for a point). "split": the share of steps on which some agent holds F4; R_at
per episode is T · split · "R_at per split step". "Local" is the central rule at each agent's
own estimate of β, with π_f's communication and no network: what imitation learning adds to π_f
is IL's margin over it.

## Events (Fig. 4a)

![Fig. 4a](fig4a_events.png)

## Communication per episode (Table III; 1 kB = 1000 B)

{table_iii}

## R_at during fine-tuning (Fig. 4b)

![Fig. 4b](fig4b_r_at.png)

Training episodes of the AT (under CE) and IA (under IL) runs, trailing mean over 10 iterations.

![R_at's parts](fig4c_r_at_parts.png)

R_at's parts on the evaluation episodes: R_at per episode = T · (share of steps split) · (R_at
per split step). Groups are counted as docs/assumptions.md ("Reward") says: every group some
agent chose, once, and R_at sums the centre distances over ordered pairs of them, so a clean
split into two F4 d apart gives -2d, and a step on which agents disagree (an F8 chosen by some,
F4 by others) adds the F8 centre's distance to each F4 centre as well.

## Learning curves of the other stages

{curves}

## An IA-MAPPO episode

![IA-MAPPO episode]({gif})

Episode {env_index} of 16 seeded episodes (seed {gif_seed}): {shown}. It is well-formed on
{formed:.0%} of its steps.
"""
