"""Tests of pedlog.evaluation.simulate: smoothing beats raw range, no id switches where walkers do not cross."""

from __future__ import annotations

import pytest

from pedlog.evaluation import simulate
from pedlog.evaluation.simulate import SimResult, default_scenarios, run_scenario

SCENARIOS = {sc.name: sc for sc in default_scenarios()}


@pytest.fixture(scope="module")
def results() -> dict[str, SimResult]:
    return {name: run_scenario(sc) for name, sc in SCENARIOS.items()}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_smoothed_rmse_at_most_0_6_of_raw(results: dict[str, SimResult], name: str) -> None:
    # separate-heights included: walkers far from the 1.70 m prior bias each frame's range, and the tracks learn
    # their persons' heights to remove it (pedlog.tracking.smoothing).
    res = results[name]
    assert res.detections > 200
    assert res.smoothed_rmse_m <= 0.6 * res.raw_rmse_m, res


def test_learning_each_persons_height_is_what_removes_the_bias() -> None:
    from pedlog.tracking.smoothing import RangeSmoother

    sc = SCENARIOS["separate-heights"]
    without = run_scenario(sc, smoother=RangeSmoother(learn_stature=False))
    assert without.smoothed_rmse_m > 0.75 * without.raw_rmse_m  # a bias the filter alone cannot average away


@pytest.mark.parametrize("name", [n for n, sc in SCENARIOS.items() if not sc.crossing])
def test_no_id_switch_where_walkers_do_not_cross(results: dict[str, SimResult], name: str) -> None:
    res = results[name]
    assert res.max_truth_iou == 0.0  # the scenario's premise: no two truth boxes ever overlap
    assert res.id_switches == 0, res.per_walker_switches
    assert res.tracks == len(SCENARIOS[name].walkers)


def test_crossing_scenario_crosses_and_keeps_ids(results: dict[str, SimResult]) -> None:
    res = results["crossing"]
    assert res.max_truth_iou > 0.3
    assert res.id_switches == 0, res.per_walker_switches


def test_main_prints_the_table(capsys) -> None:
    assert simulate.main(["--duration", "2"]) == 0
    out = capsys.readouterr().out
    assert "raw RMSE" in out and all(name in out for name in SCENARIOS)
