"""Scenario data: shipped files load, free-point sampling keeps its promises."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from aquashield.sim_fmu.scenario import SCENARIO_DIR, ScenarioError, TargetMode, load_scenario, with_collision_margin


@pytest.mark.parametrize("name", ["training", "evaluation", "test", "varied"])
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


# ------------------------------------------------------------------ random layouts
def _varied(tmp_path, extra: str = "", presence: float = 0.4) -> Path:
    path = tmp_path / "varied.toml"
    path.write_text(f"""
[[circle]]
north_m = 0.0
east_m = 0.0
radius_m = 2.0
[random_layout]
circles = 10
boxes = 5
presence = {presence}
{extra}
""")
    return path


def test_a_random_layout_draws_its_pool_once_from_its_seed(tmp_path):
    a, b = load_scenario(_varied(tmp_path)), load_scenario(_varied(tmp_path))
    assert len(a.pool_circles) == 11 and len(a.pool_boxes) == 5
    assert a.pool_circles[0] == a.circles[0]  # the listed obstacles come first
    assert a.pool_circles == b.pool_circles and a.pool_boxes == b.pool_boxes
    other = load_scenario(_varied(tmp_path, "seed = 7"))
    assert other.pool_circles[1:] != a.pool_circles[1:]
    assert all(1.0 <= c.radius_m <= 2.5 for c in a.pool_circles[1:])
    p = a.fmu_parameters()
    assert p["nCircles"] == 11 and p["nBoxes"] == 5 and p["box[4].halfWidth"] == a.pool_boxes[4].half_width_m


def test_each_obstacle_is_present_with_the_stated_probability(tmp_path):
    sc = load_scenario(_varied(tmp_path, presence=0.3))
    rng = np.random.default_rng(0)
    layouts = [sc.draw_layout(rng) for _ in range(4000)]
    circles = np.array([[c >> i & 1 for i in range(11)] for c, _ in layouts])
    boxes = np.array([[b >> i & 1 for i in range(5)] for _, b in layouts])
    assert not (np.array([c for c, _ in layouts]) >> 11).any() and not (np.array([b for _, b in layouts]) >> 5).any()
    assert np.abs(circles.mean(axis=0) - 0.3).max() < 0.04 and np.abs(boxes.mean(axis=0) - 0.3).max() < 0.04
    # a fixed layout is the whole pool and draws nothing from the stream
    fixed, rng = load_scenario("training"), np.random.default_rng(1)
    assert fixed.draw_layout(rng) == (-1, -1) and rng.random() == np.random.default_rng(1).random()


def test_points_sampled_in_a_drawn_layout_clear_its_obstacles_only(tmp_path):
    sc = load_scenario(_varied(tmp_path, presence=0.5))
    rng = np.random.default_rng(2)
    inside_absent = 0
    for _ in range(40):
        layout = sc.draw_layout(rng)
        raster = sc.layout_raster(layout)
        pts = np.array([sc.sample_free_point(rng, 2.0, raster=raster) for _ in range(50)])
        assert sc.point_clearance(pts[:, 0], pts[:, 1], layout).min() >= 2.0
        inside_absent += int((sc.point_clearance(pts[:, 0], pts[:, 1]) < 2.0).sum())
    assert inside_absent > 0  # absent obstacles leave their space to the boat


@pytest.mark.parametrize("extra, message", [
    ("presence = 0.0", r"random_layout.presence = 0.0 must lie in \(0, 1\]"),
    ("circles = -1", "must not be negative"),
    ("circles = 40", "41 circles and 5 boxes .* at most 32 circles"),
    ("circle_radius_m = [2.0, 1.0]", "the low end must not exceed the high end"),
    ("box_half_width_m = [0.0, 1.0]", r"random_layout.box_half_width_m = \[0.0, 1.0\] must be positive"),
    ("circle_radius_m = 1.0", r"random_layout.circle_radius_m = 1.0 must be an array of 2 entries \(float, float\)"),
])
def test_bad_random_layouts_are_refused_with_the_key(tmp_path, extra, message):
    text = _varied(tmp_path).read_text()
    for key in ("presence", "circles", "circle_radius_m", "box_half_width_m"):
        if extra.startswith(key + " "):
            text = "\n".join(line for line in text.splitlines() if not line.startswith(key + " "))
    path = tmp_path / "bad.toml"
    path.write_text(text.replace("[random_layout]", "[random_layout]\n" + extra))
    with pytest.raises(ScenarioError, match=message):
        load_scenario(path)


@pytest.mark.parametrize("margin, message", [("-0.1", r"must lie in \[0, 1.0\) metres"),
                                             ("1.0", r"must lie in \[0, 1.0\) metres"),
                                             ("nan", "must be a finite number")])
def test_a_collision_margin_outside_its_range_is_refused_with_the_key(tmp_path, margin, message):
    text = (SCENARIO_DIR / "training.toml").read_text()
    path = tmp_path / "margin.toml"
    path.write_text(text.replace("[episode]", f"[episode]\ncollision_margin_m = {margin}"))
    with pytest.raises(ScenarioError, match=rf"episode.collision_margin_m = {margin} {message}"):
        load_scenario(path)
    with pytest.raises(ScenarioError, match=r"collision margin = .* must lie in \[0, 1.0\) metres"):
        with_collision_margin("training", float(margin))


def test_with_collision_margin_changes_only_the_margin():
    base = load_scenario("evaluation")
    sc = with_collision_margin("evaluation", 0.3)
    assert sc.episode.collision_margin_m == 0.3 and base.episode.collision_margin_m == 0.0
    assert replace(sc, episode=base.episode) == base
