"""Tests of pedlog.simulate: smoothing beats raw range, no id switches where walkers do not cross."""

from __future__ import annotations

import pytest

from pedlog import simulate
from pedlog.simulate import SimResult, default_scenarios, run_scenario

SCENARIOS = {sc.name: sc for sc in default_scenarios()}


@pytest.fixture(scope="module")
def results() -> dict[str, SimResult]:
    return {name: run_scenario(sc) for name, sc in SCENARIOS.items()}


@pytest.mark.parametrize("name", [n for n, sc in SCENARIOS.items() if not sc.height_bias])
def test_smoothed_rmse_at_most_0_6_of_raw(results: dict[str, SimResult], name: str) -> None:
    res = results[name]
    assert res.detections > 200
    assert res.smoothed_rmse_m <= 0.6 * res.raw_rmse_m, res


def test_height_bias_is_not_made_worse(results: dict[str, SimResult]) -> None:
    # Walkers far from the 1.70 m prior bias their fused range per person; the smoother cannot remove a bias.
    res = results["separate-heights"]
    assert res.smoothed_rmse_m < res.raw_rmse_m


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
