"""Collision anatomy: the contact bearing from the scenario's geometry, the motion modes, and a real run."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from aquashield.sim_fmu.anatomy import Contact, Mode, Step, classify, collision_anatomy, contact_bearing_deg, summary
from aquashield.sim_fmu.scenario import Circle, load_scenario


def _window(surge=2.0, yaw=0.0, motors=(1.0, 1.0), n=30) -> list[Step]:
    return [Step(-(n - i) * 0.1, 0.0, 0.0, 0.0, surge, yaw, (10.0,) * 15, 20.0, 0.0, motors, False, ())
            for i in range(n)]


@pytest.mark.parametrize("heading_deg, expect", [(0.0, 0.0), (90.0, -90.0), (-90.0, 90.0), (180.0, 180.0)])
def test_the_contact_bearing_points_at_the_nearest_obstacle(heading_deg, expect):
    sc = load_scenario("training")
    # one circle 3 m north of a point in open water, far from the walls
    sc = replace(sc, circles=(Circle(north_m=3.0, east_m=0.0, radius_m=1.0),), boxes=())
    a = sc.arena
    sc = replace(sc, arena=replace(a, north_min_m=-40.0, north_max_m=40.0, east_min_m=-40.0, east_max_m=40.0))
    b = contact_bearing_deg(sc, (1, 0), 0.0, 0.0, math.radians(heading_deg))
    assert math.isclose(abs(math.remainder(b - expect, 360.0)), 0.0, abs_tol=1.0), b


@pytest.mark.parametrize("window, bearing, contact, mode", [
    (_window(surge=0.1, motors=(0.0, 0.0)), 100.0, Contact.BESIDE, Mode.DRIFTING),
    (_window(surge=-0.8, motors=(-1.0, -1.0)), 170.0, Contact.ASTERN, Mode.BACKING),
    (_window(surge=0.6, motors=(1.0, -1.0), yaw=20.0), 120.0, Contact.BESIDE, Mode.PIVOTING),
    (_window(surge=1.9, motors=(1.0, 0.0), yaw=15.0), 30.0, Contact.AHEAD, Mode.TURNING),
    (_window(surge=2.9, motors=(1.0, 1.0), yaw=1.0), -10.0, Contact.AHEAD, Mode.HEAD_ON),
    (_window(surge=2.0, motors=(1.0, 1.0), yaw=1.0), 90.0, Contact.BESIDE, Mode.OTHER),
])
def test_each_mode_is_told_apart(window, bearing, contact, mode):
    assert classify(window, bearing) == (contact, mode)


def test_backing_into_something_ahead_is_not_called_backing():
    # net astern with the obstacle ahead: a brake that came too late, judged by the motion
    assert classify(_window(surge=1.5, motors=(-1.0, -1.0)), 5.0)[1] is not Mode.BACKING


def test_a_run_describes_every_collision(tmp_path):
    from aquashield.policies.reference import write_reference_policy

    # the hand-written reference controller collides now and then on the test scenario
    policy = write_reference_policy(tmp_path / "ref.onnx", True)
    r = collision_anatomy(policy, "test", episodes=40, seed=0)
    assert r["reached"] + r["collisions"] + r["timeouts"] == 40
    described = r["collisions_described"]
    assert len(described) == r["collisions"] > 0
    for c in described:
        assert c.window and c.window[-1].t_s == pytest.approx(-0.1) and len(c.window) <= 30
        assert c.mode in Mode and c.contact in Contact and math.isfinite(c.contact_bearing_deg)
    s = summary([r])
    assert s["collisions"] == r["collisions"] and sum(s["by_mode"].values()) == r["collisions"]
