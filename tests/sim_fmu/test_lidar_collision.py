"""Lidar ranges equal analytic ray-circle / ray-box / ray-wall intersections; collisions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aquashield.core.contract import RAY_ANGLES_DEG
from aquashield.sim_fmu.fmu import LIDAR_FIELDS, ResetRequest
from tests.conftest import CALM, col, place

RANGE = 10.0


def lidar(fmu) -> np.ndarray:
    return np.stack([col(fmu, f) for f in LIDAR_FIELDS], axis=1)


def ray_dirs(heading_deg: float) -> np.ndarray:
    """Unit (north, east) of each ray: ray i is +90 - i*180/14 deg from the bow, + to port."""
    a = np.radians(heading_deg - np.asarray(RAY_ANGLES_DEG))
    return np.stack([np.cos(a), np.sin(a)], axis=1)


def analytic_circle(p, d, c, r) -> float:
    """Smallest t >= 0 with |p + t d - c| = r (inf if none), by the quadratic formula."""
    f = np.asarray(p) - np.asarray(c)
    b, cc = 2 * f @ d, f @ f - r * r
    disc = b * b - 4 * cc
    if disc < 0:
        return math.inf
    t = (-b - math.sqrt(disc)) / 2
    return t if t >= 0 else math.inf


def analytic_box(p, d, centre, hl, hw, angle_deg) -> float:
    """Smallest t >= 0 where the ray meets the box, by intersecting its 4 edges."""
    ang = math.radians(angle_deg)
    ax, ay = np.array([math.cos(ang), math.sin(ang)]), np.array([-math.sin(ang), math.cos(ang)])
    corners = [np.asarray(centre) + sx * hl * ax + sy * hw * ay for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1))]
    best = math.inf
    for i in range(4):
        a, b = corners[i], corners[(i + 1) % 4]
        m = np.array([d, a - b]).T
        if abs(np.linalg.det(m)) < 1e-12:
            continue
        t, s = np.linalg.solve(m, a - np.asarray(p))
        if t >= 0 and 0 <= s <= 1:
            best = min(best, t)
    return best


def arena(**kw):
    base = CALM | {"arena.northMin": -30.0, "arena.northMax": 30.0, "arena.eastMin": -30.0,
                   "arena.eastMax": 30.0, "lidar.maxRange": RANGE}
    return base | kw


@pytest.mark.parametrize("heading_deg", [0.0, 37.0, -120.0])
def test_lidar_matches_ray_circle_intersections(open_fmu, heading_deg):
    circles = [((4.0, 1.0), 1.5), ((-2.0, -5.0), 2.0), ((1.0, 6.5), 1.0)]
    p = arena(nCircles=3)
    for i, ((n, e), r) in enumerate(circles):
        p |= {f"circle[{i}].north": n, f"circle[{i}].east": e, f"circle[{i}].radius": r}
    fmu = open_fmu(1, p)
    place(fmu, [(0.0, 0.0, heading_deg)])
    got = lidar(fmu)[0]
    hits = 0
    for i, d in enumerate(ray_dirs(heading_deg)):
        expected = min(RANGE, *(analytic_circle((0, 0), d, c, r) for c, r in circles))
        assert got[i] == pytest.approx(expected, abs=1e-9), f"ray {i}"
        hits += expected < RANGE
    assert hits >= 3  # the layout is seen by several rays


def test_lidar_matches_ray_box_intersections(open_fmu):
    boxes = [((5.0, 0.0), 2.0, 0.5, 30.0), ((-1.0, 4.0), 1.0, 1.5, -60.0)]
    p = arena(nBoxes=2)
    for i, ((n, e), hl, hw, ang) in enumerate(boxes):
        p |= {f"box[{i}].north": n, f"box[{i}].east": e, f"box[{i}].halfLength": hl,
              f"box[{i}].halfWidth": hw, f"box[{i}].angle": math.radians(ang)}
    fmu = open_fmu(1, p)
    place(fmu, [(0.0, 0.0, 10.0)])
    got = lidar(fmu)[0]
    hits = 0
    for i, d in enumerate(ray_dirs(10.0)):
        expected = min(RANGE, *(analytic_box((0, 0), d, c, hl, hw, a) for c, hl, hw, a in boxes))
        assert got[i] == pytest.approx(expected, abs=1e-9), f"ray {i}"
        hits += expected < RANGE
    assert hits >= 3


def test_lidar_sees_the_arena_walls_and_saturates_at_max_range(open_fmu):
    fmu = open_fmu(1, arena())
    place(fmu, [(25.0, 0.0, 0.0)])  # 5 m from the northern wall, facing it
    got = lidar(fmu)[0]
    for i, d in enumerate(ray_dirs(0.0)):
        expected = 5.0 / d[0] if d[0] > 1e-12 else math.inf
        assert got[i] == pytest.approx(min(RANGE, expected), abs=1e-9)
    assert got[7] == pytest.approx(5.0)
    assert got[0] == got[14] == RANGE  # abeam rays run along the wall


def test_lidar_rays_run_left_to_right(open_fmu):
    p = arena(nCircles=1) | {"circle[0].north": 0.0, "circle[0].east": -4.0, "circle[0].radius": 1.0}
    fmu = open_fmu(1, p)
    place(fmu, [(0.0, 0.0, 0.0)])  # facing North, obstacle to port (West)
    got = lidar(fmu)[0]
    assert got[0] == pytest.approx(3.0)  # port abeam
    assert got[14] == RANGE


def test_clearance_is_the_hull_distance(open_fmu):
    p = arena(nCircles=1) | {"circle[0].north": 5.0, "circle[0].east": 0.0, "circle[0].radius": 1.0}
    fmu = open_fmu(2, p)
    place(fmu, [(0.0, 0.0, 0.0), (0.0, 0.0, 90.0)])
    c = col(fmu, "clearance")
    assert c[0] == pytest.approx(5.0 - 1.0 - 1.0)    # bow (half length 1.0 m) to the circle
    assert c[1] == pytest.approx(5.0 - 1.0 - 0.54)   # beam (half beam 0.54 m) to the circle


def test_driving_into_an_obstacle_is_a_collision_and_stops_the_boat(open_fmu):
    p = arena(nCircles=1) | {"circle[0].north": 8.0, "circle[0].east": 0.0, "circle[0].radius": 1.0}
    fmu = open_fmu(1, p)
    place(fmu, [(0.0, 0.0, 0.0)])
    fmu.inputs[:] = 1.0
    for _ in range(100):
        fmu.step()
    assert col(fmu, "clearance")[0] == 0.0
    north = col(fmu, "north")[0]
    assert 6.0 <= north <= 6.0 + 0.15  # stopped within one internal step of the bow touching
    fmu.step()
    assert col(fmu, "north")[0] == north and col(fmu, "surgeSpeed")[0] == 0.0


def test_leaving_the_arena_is_a_collision(open_fmu):
    fmu = open_fmu(1, arena())
    place(fmu, [(0.0, 25.0, 90.0)])
    fmu.inputs[:] = 1.0
    for _ in range(60):
        fmu.step()
    assert col(fmu, "clearance")[0] == 0.0
    # Contact is detected at the end of an internal step: the bow (1 m ahead of the centre)
    # is at most one step's travel (3 m/s * 0.05 s) past the wall at x = 30 m.
    assert 29.0 <= col(fmu, "east")[0] <= 29.0 + 0.15


def test_gps_and_compass_report_the_pose(open_fmu):
    p = arena() | {"gps.noiseStd": 0.0, "compass.noiseStd": 0.0, "gps.originLatitude": 45.0,
                   "gps.originLongitude": 10.0, "gps.rate": 2.0}
    fmu = open_fmu(1, p)
    place(fmu, [(20.0, 10.0, 30.0)])
    # One degree of latitude at 45 N is 111 132.95 m, one of longitude 78 847 m (WGS-84).
    assert col(fmu, "gpsLatitude")[0] == pytest.approx(45.0 + 20.0 / 111132.95, rel=0, abs=1e-8)
    assert col(fmu, "gpsLongitude")[0] == pytest.approx(10.0 + 10.0 / 78847.0, rel=0, abs=1e-8)
    assert col(fmu, "compassHeading")[0] == pytest.approx(math.radians(30.0))
    times = []
    for _ in range(10):
        fmu.step()
        times.append(col(fmu, "gpsFixTime")[0])
    assert sorted(set(times)) == pytest.approx([0.0, 0.5, 1.0])  # a fix every 0.5 s at 2 Hz


def test_a_boat_sees_and_hits_only_the_obstacles_of_its_masks(open_fmu):
    """Boat 0 has the whole pool; boat 1's masks (taken at its reset) drop circle 0 and box 1."""
    p = arena(nCircles=2, nBoxes=2) | {
        "circle[0].north": 5.0, "circle[0].east": 0.0, "circle[0].radius": 1.0,    # dead ahead
        "circle[1].north": 0.0, "circle[1].east": -5.0, "circle[1].radius": 1.0,   # to port
        "box[0].north": 0.0, "box[0].east": 6.0, "box[0].halfLength": 1.0, "box[0].halfWidth": 1.0,
        "box[1].north": -0.8, "box[1].east": 0.0, "box[1].halfLength": 0.3, "box[1].halfWidth": 0.3}  # under the stern
    fmu = open_fmu(2, p)
    fmu.request_resets([ResetRequest(0, 0.0, 0.0, 0.0, 1), ResetRequest(1, 0.0, 0.0, 0.0, 2, 0b10, 0b01)])
    fmu.step()
    got, clear = lidar(fmu), col(fmu, "clearance")
    assert clear[0] == 0.0  # box 1 overlaps boat 0's hull: collided at its reset
    assert got[1, 7] == RANGE and got[0, 7] == pytest.approx(4.0)   # circle 0 absent for boat 1
    assert got[1, 0] == pytest.approx(4.0) and got[1, 14] == pytest.approx(5.0)  # circle 1 and box 0 present
    assert clear[1] == pytest.approx(5.0 - 1.0 - 0.54)  # nearest present obstacle: the beam to circle 1
    fmu.inputs[:] = 1.0
    for _ in range(40):
        fmu.step()
    assert col(fmu, "north")[1] > 8.0 and col(fmu, "clearance")[1] > 0.0  # sailed through absent circle 0
