"""Physics with numbers: speed, turning, deceleration, waves, current, convergence."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.conftest import CALM, OPEN_WATER, col, place


def run(fmu, steps: int, left: float, right: float) -> None:
    fmu.inputs[:, 0], fmu.inputs[:, 1] = left, right
    for _ in range(steps):
        fmu.step()


def test_calm_water_top_speed_is_about_3_mps(open_fmu):
    fmu = open_fmu(1, CALM | OPEN_WATER)
    place(fmu, [(0.0, 0.0, 0.0)])
    run(fmu, 600, 1.0, 1.0)
    u = col(fmu, "surgeSpeed")[0]
    assert 2.8 <= u <= 3.2
    assert abs(col(fmu, "swaySpeed")[0]) < 1e-9 and abs(col(fmu, "yawRate")[0]) < 1e-9
    assert col(fmu, "north")[0] > 150.0  # 60 s mostly at top speed


def test_reverse_is_weaker_than_forward(open_fmu):
    fmu = open_fmu(2, CALM | OPEN_WATER)
    place(fmu, [(0.0, 0.0, 0.0), (0.0, 20.0, 0.0)])
    fmu.inputs[0] = (1.0, 1.0)
    fmu.inputs[1] = (-1.0, -1.0)
    for _ in range(600):
        fmu.step()
    u = col(fmu, "surgeSpeed")
    assert u[0] > 0 > u[1]
    assert 0.4 < -u[1] / u[0] < 0.9  # asymmetric propellers: 13.6 vs 24.4 kgf bollard pull


def test_differential_thrust_turns_toward_the_weaker_motor(open_fmu):
    fmu = open_fmu(2, CALM | OPEN_WATER)
    place(fmu, [(0.0, 0.0, 0.0), (0.0, 100.0, 0.0)])
    fmu.inputs[0] = (1.0, 0.0)   # more port thrust: turn to starboard, r > 0
    fmu.inputs[1] = (0.0, 1.0)
    for _ in range(200):
        fmu.step()
    r = col(fmu, "yawRate")
    assert r[0] > 0 > r[1]
    assert r[0] == pytest.approx(-r[1], rel=1e-9)  # symmetric hull
    # Steady yaw rate of the Otter-class hull: 0.2 .. 0.4 rad/s (11 .. 23 deg/s).
    assert 0.2 < r[0] < 0.4
    # Opposite motors spin the boat about itself at a higher rate and little speed.
    place(fmu, [(0.0, 0.0, 0.0), (0.0, 100.0, 0.0)])
    fmu.inputs[0] = (1.0, -1.0)
    for _ in range(200):
        fmu.step()
    assert col(fmu, "yawRate")[0] > r[0]
    assert abs(col(fmu, "surgeSpeed")[0]) < 1.0


def test_deceleration_at_zero_thrust(open_fmu):
    fmu = open_fmu(1, CALM | OPEN_WATER)
    place(fmu, [(0.0, 0.0, 0.0)])
    run(fmu, 400, 1.0, 1.0)
    u0 = col(fmu, "surgeSpeed")[0]
    speeds = []
    fmu.inputs[:] = 0.0
    for _ in range(100):
        fmu.step()
        speeds.append(col(fmu, "surgeSpeed")[0])
    assert np.all(np.diff(speeds) < 0)          # monotone coast-down
    assert speeds[19] < 0.6 * u0                 # quadratic drag bites within 2 s
    assert 0.0 < speeds[-1] < 0.5                # linear drag leaves a slow tail after 10 s


def drift_distance(open_fmu, hs: float, seconds: float = 60.0, boats: int = 16) -> np.ndarray:
    p = OPEN_WATER | {"waves.Hs": hs, "waves.HsMin": hs, "waves.HsMax": hs, "waves.Tp": 2.0,
                      "waves.direction": math.radians(90.0)}
    fmu = open_fmu(boats, p)
    place(fmu, [(0.0, 0.0, 0.0)] * boats, seed=11)
    run(fmu, int(seconds / 0.1), 0.0, 0.0)
    return col(fmu, "east")  # waves travel East


def test_waves_drift_the_boat_more_in_higher_seas(open_fmu):
    calm, low, high = (drift_distance(open_fmu, hs).mean() for hs in (0.0, 0.3, 0.6))
    assert calm == 0.0
    assert 0.0 < low < high
    assert high / low > 2.0  # mean drift force grows like Hs^2


def test_wave_elevation_has_the_spectrum_variance(open_fmu):
    hs = 0.4
    fmu = open_fmu(8, OPEN_WATER | {"waves.Hs": hs, "waves.HsMin": hs, "waves.HsMax": hs})
    place(fmu, [(0.0, 10.0 * k, 0.0) for k in range(8)])
    fmu.inputs[:] = 0.0
    samples = []
    for _ in range(3000):
        fmu.step()
        samples.append(col(fmu, "waveElevation"))
    std = np.asarray(samples).std()
    assert std == pytest.approx(hs / 4.0, rel=0.2)  # m0 = Hs^2 / 16


def test_sea_state_drifts_within_its_bounds(open_fmu):
    p = OPEN_WATER | {"waves.Hs": 0.3, "waves.HsMin": 0.2, "waves.HsMax": 0.45,
                      "waves.directionDrift": math.radians(30.0), "waves.driftTime": 20.0}
    fmu = open_fmu(4, p)
    place(fmu, [(0.0, 20.0 * k, 0.0) for k in range(4)])
    hs, wd = [], []
    for _ in range(1200):
        fmu.step()
        hs.append(col(fmu, "seaStateHs"))
        wd.append(col(fmu, "seaStateDirection"))
    hs, wd = np.asarray(hs), np.asarray(wd)
    assert hs.min() >= 0.2 and hs.max() <= 0.45
    assert np.abs(wd).max() <= math.radians(30.0) + 1e-12
    assert hs.std() > 0.01 and wd.std() > math.radians(2.0)  # it does move


def test_current_carries_an_idle_boat(open_fmu):
    fmu = open_fmu(1, CALM | OPEN_WATER | {"current.speed": 0.5, "current.direction": math.radians(90.0)})
    place(fmu, [(0.0, 0.0, 0.0)])
    run(fmu, 100, 0.0, 0.0)
    assert col(fmu, "east")[0] == pytest.approx(5.0, rel=1e-6)
    assert abs(col(fmu, "north")[0]) < 1e-9
    # Speed over ground in the body frame: the boat faces North, the current sets East.
    assert col(fmu, "swaySpeed")[0] == pytest.approx(0.5, rel=1e-9)


def test_a_current_spread_gives_each_reset_its_own_current_and_leaves_the_sea_alone(open_fmu):
    spread = {"current.speed": 0.3, "current.direction": math.radians(90.0), "current.speedSpread": 0.2,
              "current.directionSpread": math.radians(60.0)}
    waves = CALM | {"waves.directionDrift": math.radians(30.0), "waves.driftTime": 5.0}  # a drift, no forces
    fmu = open_fmu(8, OPEN_WATER | waves | spread)
    plain = open_fmu(8, OPEN_WATER | waves | {"current.speed": 0.3, "current.direction": math.radians(90.0)})
    drift = []
    for f in (fmu, plain):
        place(f, [(0.0, 20.0 * k, 0.0) for k in range(8)])
        eta = []
        for _ in range(50):
            f.step()
            eta.append([col(f, "seaStateHs"), col(f, "seaStateDirection")])
        # a boat at rest relative to the water moves over ground with its current: (u, v) over
        # ground in the body frame of a boat facing North is (current North, current East)
        drift.append((col(f, "surgeSpeed") + 1j * col(f, "swaySpeed"), np.asarray(eta)))
    (c, eta), (c0, eta0) = drift
    np.testing.assert_array_equal(eta, eta0)  # the same sea drift: the draw has its own generator
    assert eta.std(axis=0).max() > 0  # which does drift
    assert np.abs(c0 - 0.3j).max() < 1e-9
    speed, direction = np.abs(c), np.degrees(np.angle(c))
    assert speed.min() >= 0.1 - 1e-9 and speed.max() <= 0.5 + 1e-9
    assert direction.min() >= 30.0 - 1e-6 and direction.max() <= 150.0 + 1e-6
    assert speed.std() > 0.03 and direction.std() > 10.0  # the boats do differ
    place(fmu, [(0.0, 20.0 * k, 0.0) for k in range(8)], seed=1)  # the same reset seeds: the same currents
    for _ in range(50):
        fmu.step()
    np.testing.assert_allclose(col(fmu, "surgeSpeed") + 1j * col(fmu, "swaySpeed"), c, atol=1e-9)


def test_results_converge_as_the_internal_step_shrinks(open_fmu):
    finals = []
    for h in (0.1, 0.05, 0.025, 0.0125):
        fmu = open_fmu(1, OPEN_WATER | {"solver.step": h, "waves.Hs": 0.4, "waves.HsMin": 0.4,
                                        "waves.HsMax": 0.4})
        place(fmu, [(0.0, 0.0, 0.0)], seed=3)
        fmu.inputs[:] = (1.0, 0.4)
        for _ in range(200):
            fmu.step()
        finals.append(np.array([col(fmu, f)[0] for f in ("north", "east", "heading")]))
    errs = [np.abs(finals[i] - finals[i + 1]).max() for i in range(3)]
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.05  # metres / radians after 20 s of turning in waves
