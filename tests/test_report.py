"""The report's claims, tables and figures on hand-built summaries."""

from pathlib import Path

import pytest
from PIL import Image

from iamappo.common.runlog import RunLog
from iamappo.evaluation.report import (
    check_claims,
    claims_markdown,
    communication_markdown,
    methods_markdown,
    plot_events,
    plot_returns,
    r_at_trend,
)


def summary(r: float, comm_kb: float, up_kb: float = 0.0) -> dict[str, float]:
    return {
        "R_per_episode": r,
        "R_per_episode_ci95": 5.0,
        "R_per_step": r / 200,
        "R_per_step_ci95": 0.025,
        "R_f": r / 4,
        "R_a": r / 4,
        "R_e": r / 2,
        "R_at": -10.0,
        "collisions": 3.0,
        "disconnections": 100.0,
        "out_of_area": 2.0,
        "switches": 50.0,
        "comm_up_kB": up_kb,
        "comm_down_kB": comm_kb - up_kb,
        "comm_overall_kB": comm_kb,
    }


PAPERLIKE = {
    "RAN": summary(-2000, 14.6, 14.4),
    "CE": summary(-800, 14.6, 14.4),
    "AT": summary(-700, 14.6, 14.4),
    "LF": summary(-830, 11.38, 11.2),
    "IL": summary(-850, 4.7),
    "IA": summary(-870, 4.8),
}


def verdicts(methods, r_at=None) -> dict[str, bool | None]:
    return {c.text: c.holds for c in check_claims(methods, r_at or {})}


def test_claims_hold_on_a_paperlike_outcome() -> None:
    got = verdicts(PAPERLIKE, {"CE": (-150.0, -100.0), "IL": (-60.0, -40.0)})
    assert all(got.values()), got
    assert len(got) == 8


def test_each_claim_can_fail() -> None:
    bad = dict(PAPERLIKE)
    bad["RAN"] = summary(-500, 14.6, 14.4)  # no longer the worst
    bad["IL"] = summary(-700, 9.0)  # beats CE; over half of LF's 11.38
    bad["IA"] = summary(-881, 4.8)  # 10.1 % more penalty than CE
    bad["AT"] = summary(-801, 14.6, 14.4)
    got = verdicts(bad, {"CE": (-100.0, -150.0)})
    assert got["RAN-MAPPO is the worst on average R(t)"] is False
    assert got["CE-MAPPO beats IL-MAPPO"] is False
    assert got["AT-MAPPO >= CE-MAPPO"] is False
    assert got["IA-MAPPO within 10 % of CE-MAPPO"] is False
    assert got["IL-MAPPO communication well under half of CE and LF"] is False
    assert got["IA-MAPPO communication well under half of CE and LF"] is True
    assert got["R_at improves during fine-tuning under CE (Fig. 4b)"] is False
    # exactly at 10 %: still within
    edge = dict(PAPERLIKE, IA=summary(-880, 4.8))
    assert verdicts(edge)["IA-MAPPO within 10 % of CE-MAPPO"] is True


def test_missing_methods_are_not_measured() -> None:
    got = verdicts({"CE": PAPERLIKE["CE"]})
    assert got["CE-MAPPO beats IL-MAPPO"] is None
    assert got["RAN-MAPPO is the worst on average R(t)"] is None
    assert "not measured" in claims_markdown(check_claims({"CE": PAPERLIKE["CE"]}, {}))


def test_r_at_trend_averages_the_first_and_last_fifth(tmp_path: Path) -> None:
    log = RunLog(tmp_path, ("episode/R_at",), tensorboard=False)
    values = [-10.0, -9.0, -8.0, -7.0, -6.0, -5.0, -4.0, -3.0, -2.0, -1.0]
    log.log(1, {})  # an iteration with no finished episode
    for step, v in enumerate(values, start=2):
        log.log(step, {"episode/R_at": v})
    log.close()
    assert r_at_trend(tmp_path / "metrics.csv") == (-9.5, -1.5)
    empty = RunLog(tmp_path / "empty", ("episode/R_at",), tensorboard=False)
    empty.log(1, {})
    empty.close()
    with pytest.raises(ValueError, match="no finished episodes"):
        r_at_trend(tmp_path / "empty" / "metrics.csv")


def test_tables_and_figures(tmp_path: Path) -> None:
    table = communication_markdown(PAPERLIKE)
    assert "| CE | 14.40 | 0.20 | 14.60 | CE/RAN-MAPPO | 11.70 | 1.44 | 13.14 |" in table
    assert "| IL | - | 4.70 | 4.70 | IL-MAPPO |" in table
    assert methods_markdown(PAPERLIKE).count("\n") == 1 + len(PAPERLIKE)
    for plot in (plot_returns, plot_events):
        out = plot(PAPERLIKE, tmp_path / f"{plot.__name__}.png")
        assert Image.open(out).size[0] > 300
