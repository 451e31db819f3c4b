"""Scenario data: shipped files load, free-point sampling keeps its promises."""

from __future__ import annotations

import numpy as np
import pytest

from sim_fmu.scenario import TargetMode, load_scenario


@pytest.mark.parametrize("name", ["training", "evaluation", "test"])
def test_shipped_scenarios_load(name):
    sc = load_scenario(name)
    assert sc.name == name and (sc.circles or sc.boxes)


def test_evaluation_has_a_fixed_tour_and_test_has_other_obstacles():
    ev, tr, te = (load_scenario(n) for n in ("evaluation", "training", "test"))
    assert ev.targets.mode is TargetMode.SEQUENCE and len(ev.targets.points) >= 10
    assert ev.circles == tr.circles and ev.boxes == tr.boxes
    assert set(te.circles).isdisjoint(tr.circles) and set(te.boxes).isdisjoint(tr.boxes)


def test_sampled_points_have_the_requested_clearance():
    sc = load_scenario("training")
    rng = np.random.default_rng(0)
    pts = np.array([sc.sample_free_point(rng, 2.5) for _ in range(2000)])
    assert sc.point_clearance(pts[:, 0], pts[:, 1]).min() >= 2.5
    # ... and cover the free space: points in every quadrant.
    assert all(((np.sign(pts[:, 0]) == a) & (np.sign(pts[:, 1]) == b)).sum() > 100
               for a in (-1, 1) for b in (-1, 1))


def test_sampled_targets_respect_the_distance_band():
    sc = load_scenario("training")
    rng = np.random.default_rng(1)
    for _ in range(500):
        n, e = sc.sample_free_point(rng, 2.0, (0.0, 10.0), 8.0, 20.0)
        assert 8.0 <= np.hypot(n, e - 10.0) <= 20.0


def test_point_clearance_of_a_box_is_exact():
    sc = load_scenario("test")  # box[0]: centre (6, -6), half extents 6 x 0.6, axis North
    d = sc.point_clearance(np.array([6.0, 6.0, 13.0]), np.array([-4.0, -6.0, -6.0]))
    assert d[0] == pytest.approx(1.4) and d[1] == 0.0 and d[2] == pytest.approx(1.0)


def test_fmu_parameters_cover_every_obstacle():
    sc = load_scenario("training")
    p = sc.fmu_parameters()
    assert p["nCircles"] == len(sc.circles) and p["nBoxes"] == len(sc.boxes)
    assert p[f"circle[{len(sc.circles) - 1}].radius"] == sc.circles[-1].radius_m
