"""The lookahead layer: the hull model against the FMU, the obstacle memory, the free space,
the drift estimate, and the control step's repairs by layer."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from aquashield.core.contract import BRAKE_POWERS, CONTROL_PERIOD_S, N_RAYS, RAY_ANGLES_DEG
from aquashield.core.index import ShieldIndex
from aquashield.policies.reference import write_reference_policy
from aquashield.runtime.control import ControlStep, Source
from aquashield.runtime.guard import ShieldGuard
from aquashield.runtime.hull import Hull
from aquashield.runtime.lookahead import FreeSpace, Lookahead, LookaheadConfig, ObstacleMemory, Vehicle
from aquashield.runtime.policy import Policy

from .test_guard_policy import _tree

RANGE = 10.0


def _wall_scan(distance_ahead_m: float) -> np.ndarray:
    """The 15 ranges of a straight wall across the bow ``distance_ahead_m`` ahead of the lidar."""
    a = np.radians(np.asarray(RAY_ANGLES_DEG))
    with np.errstate(divide="ignore"):
        r = np.where(np.cos(a) > 1e-9, distance_ahead_m / np.cos(a), np.inf)
    return np.minimum(r, RANGE)


def _state(u: float = 0.0, heading: float = 0.0, hull: Hull | None = None, powers=(0.0, 0.0)) -> tuple:
    h = hull or Hull()
    return (0.0, 0.0, heading, u, 0.0, 0.0, h.prop_command(powers[0]), h.prop_command(powers[1]))


def test_the_hull_model_flies_as_the_fmu_does():
    """The model's 3 s paths under five commands, from full speed, match the FMU's in calm water."""
    pytest.importorskip("fmpy")
    from aquashield.sim_fmu.baseline import CALM_OPEN_WATER
    from aquashield.sim_fmu.fmu import BatchFmu, ResetRequest
    from aquashield.sim_fmu.nav import VEHICLE_FIELDS

    commands = [(1.0, 1.0), (1.0, -1.0), (1.0, 0.0), (-1.0, -1.0), (0.3, -0.8)]
    hull = Hull()
    with BatchFmu.open(len(commands), CALM_OPEN_WATER) as fmu:
        fmu.request_resets([ResetRequest(k, 0.0, 0.0, 0.0, 0) for k in range(len(commands))])
        fmu.step()
        fmu.inputs[:] = 1.0
        for _ in range(50):
            fmu.step()
        idx = [fmu.out_index[f] for f in VEHICLE_FIELDS]
        start = [tuple(float(v) for v in fmu.outputs[k, idx]) for k in range(len(commands))]
        fmu.inputs[:] = np.array(commands)
        truth = []
        for _ in range(30):
            fmu.step()
            truth.append(fmu.outputs[:, idx].copy())
    for k, c in enumerate(commands):
        pred = hull.rollout(start[k], lambda _i, _x, c=c: c, 60, 0.05)[1::2]  # the FMU's solver step
        for p, t in zip(pred, truth, strict=True):
            assert math.hypot(p[0] - t[k, 0], p[1] - t[k, 1]) < 1e-3
            assert abs(math.remainder(p[2] - t[k, 2], 2 * math.pi)) < 1e-4


def test_the_memory_keeps_echoes_forgets_what_a_ray_sees_through_and_expires():
    mem = ObstacleMemory(memory_s=5.0, cell_m=0.2)
    scan = np.full(N_RAYS, RANGE)
    scan[7] = 4.0  # one echo dead ahead
    mem.add(0.0, 0.0, 0.0, 0.0, scan, RANGE)
    assert len(mem) == 1 and np.allclose(mem.points[0], (4.0, 0.0))
    mem.add(0.1, 0.0, 0.0, 0.0, scan, RANGE)
    assert len(mem) == 1  # the same cell: one point, the newest
    mem.add(1.0, 0.0, 0.0, 0.0, np.full(N_RAYS, RANGE), RANGE)  # the ray now reads past it: gone
    assert len(mem) == 0
    mem.add(2.0, 0.0, 0.0, 0.0, scan, RANGE)
    mem.add(2.1, 0.0, 0.0, math.pi, np.full(N_RAYS, RANGE), RANGE)  # turned away: out of view, kept
    assert len(mem) == 1
    mem.add(7.5, 0.0, 0.0, math.pi, np.full(N_RAYS, RANGE), RANGE)  # older than memory_s
    assert len(mem) == 0


def test_free_space_is_the_fan_in_view_and_the_water_under_the_hull():
    free = FreeSpace(memory_s=30.0, cell_m=0.25, extent_m=60.0)
    free.add(0.0, 0.0, 0.0, 0.0, np.full(N_RAYS, 6.0), RANGE)  # open to 6 m all round the front half-plane
    ahead, astern, beyond = free.known_free(np.array([3.0, -3.0, 7.0]), np.array([0.5, 0.5, 0.0]), 1.0)
    assert ahead and not astern and not beyond
    assert not free.known_free(np.array([3.0]), np.array([0.0]), 40.0)[0]  # forgotten after memory_s


def test_a_command_into_a_wall_is_not_clear_and_the_stop_is():
    look = Lookahead()
    state = _state(u=3.0, powers=(1.0, 1.0))
    look.observe(Vehicle(0.0, state, _wall_scan(5.0), RANGE))
    straight = look.look(state, (1.0, 1.0))
    assert not straight.clear and not straight.unknown and straight.contact_s <= 2.0
    assert look.look(state, None).clear  # full astern from 3 m/s stops short of 5 m


def test_backing_into_water_never_seen_is_not_clear():
    look = Lookahead()
    state = _state()
    look.observe(Vehicle(0.0, state, np.full(N_RAYS, RANGE), RANGE))  # open water ahead; astern unseen
    back = look.look(state, (-1.0, -1.0))
    assert not back.clear and back.unknown
    assert look.look(state, (1.0, 1.0)).clear
    assert Lookahead(LookaheadConfig(unknown_space=False)).look(state, (-1.0, -1.0)).clear  # nothing remembered


def test_the_drift_estimate_finds_a_steady_current():
    look = Lookahead(LookaheadConfig(drift_time_s=1.0))
    current = (0.0, 0.25)  # a boat at rest, motors off, carried east at 0.25 m/s
    for k in range(400):
        t = k * CONTROL_PERIOD_S
        look.observe(Vehicle(t, (0.0, current[1] * t, 0.0, 0.0, current[1], 0.0, 0.0, 0.0), np.full(N_RAYS, RANGE),
                             RANGE))
        look.commanded((0.0, 0.0))
    assert look.drift == pytest.approx(current, abs=0.02)
    look.clear()
    assert look.drift == (0.0, 0.0) and len(look.memory) == 0


@pytest.fixture
def policy(tmp_path) -> Policy:
    return Policy(write_reference_policy(tmp_path / "ref.onnx", True))


def _open_obs() -> np.ndarray:
    obs = np.full(17, 1.0, np.float32)
    obs[15], obs[16] = 0.3, 0.0
    return obs


def test_the_lookahead_replaces_a_command_into_a_wall_and_counts_it_by_layer(policy):
    step = ControlStep(policy, lookahead=Lookahead())
    state = _state(u=3.0, powers=(1.0, 1.0))
    obs = _open_obs()
    obs[:N_RAYS] = _wall_scan(5.0) / RANGE
    wanted = policy.decide(obs)
    cmd = step(obs, 3.0, vehicle=Vehicle(0.0, state, _wall_scan(5.0), RANGE))
    assert not cmd.look.clear and cmd.replaced
    assert cmd.source in (Source.LOOKAHEAD, Source.STOP)
    assert not np.array_equal(cmd.motors, policy.motor_table[wanted.action])
    if cmd.source is Source.LOOKAHEAD:
        assert step.lookahead.look(state, cmd.motors).clear
    assert step.sources[cmd.source] == 1 and sum(step.sources.values()) == 1
    free = ControlStep(policy, lookahead=Lookahead())(_open_obs(), 3.0,
                                                      vehicle=Vehicle(0.0, state, np.full(N_RAYS, RANGE), RANGE))
    assert free.source is Source.POLICY and free.look.clear


@pytest.mark.parametrize("surge, motors", [(1.0, BRAKE_POWERS), (0.05, (0.0, 0.0))])
def test_where_every_action_is_forbidden_the_boat_stops(policy, surge, motors):
    index = ShieldIndex(Path("x"), "", "symbolic", [_tree("all", [], forbidden=tuple(range(7)), n_outputs=7)])
    guard = ShieldGuard(index, discrete=True, motor_table=policy.motor_table)
    step = ControlStep(policy, guard)
    cmd = step(_open_obs(), surge, vehicle=Vehicle(0.0, _state(u=surge), np.full(N_RAYS, RANGE), RANGE))
    assert cmd.source is Source.STOP and cmd.verdict.blocked and cmd.action is None
    assert tuple(cmd.motors) == motors
    assert guard.interventions == 1 and step.sources[Source.STOP] == 1
    # without the lookahead's vehicle state the stop takes the forward speed given to the step
    alone = ControlStep(policy, ShieldGuard(index, discrete=True, motor_table=policy.motor_table))
    assert tuple(alone(_open_obs(), surge).motors) == motors
    assert tuple(alone.decide(_open_obs(), surge_mps=surge).motors) == motors


def test_an_echo_under_the_hull_is_forgotten():
    """The hull occupies its own water: an echo remembered there came from a pose that was off."""
    look = Lookahead()
    scan = np.full(N_RAYS, RANGE)
    scan[7] = 3.0
    look.observe(Vehicle(0.0, _state(), scan, RANGE))
    assert len(look.memory) == 1
    moved = (2.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # the estimate now puts the bow past the echo
    look.observe(Vehicle(0.1, moved, np.full(N_RAYS, RANGE), RANGE))
    assert len(look.memory) == 0


def test_inside_the_margin_a_path_that_moves_away_is_clear_and_one_that_closes_is_not():
    look = Lookahead(LookaheadConfig(unknown_space=False))
    scan = np.full(N_RAYS, RANGE)
    scan[7] = 1.0 + 0.2  # an obstacle dead ahead, 0.2 m off the bow
    state = _state()
    look.observe(Vehicle(0.0, state, scan, RANGE))
    assert look.look(state, (-1.0, -1.0)).clear  # backing away: ends farther out
    ahead = look.look(state, (1.0, 1.0))
    assert not ahead.clear and ahead.clearance_m < 0.1
    assert not look.look(state, None).clear  # staying put does not get out of the margin


def test_the_ground_velocity_finds_a_sideways_set_in_a_noisy_track():
    from aquashield.runtime.lookahead import GroundVelocity

    rng = np.random.default_rng(0)
    track = GroundVelocity(3.0)
    got = None
    for k in range(60):  # 6 s: 1 m/s north, set 0.2 m/s east, 0.3 m of position noise
        t = k * CONTROL_PERIOD_S
        got = track(t, 1.0 * t + rng.normal(0, 0.3), 0.2 * t + rng.normal(0, 0.3))
    assert got == pytest.approx((1.0, 0.2), abs=0.15)
    assert track(100.0, 0.0, 0.0) is None  # a gap starts a new track


def test_the_pose_smoother_follows_the_velocity_and_is_pulled_to_the_fix():
    from aquashield.runtime.lookahead import PoseSmoother

    smooth = PoseSmoother(3.0)
    assert smooth(0.0, 10.0, 5.0, 0.0, 0.0) == (10.0, 5.0)
    n, e = smooth(0.1, 10.5, 5.0, 1.0, 0.0)  # a 0.5 m jump of the fix, 0.1 m of motion
    assert 10.1 < n < 10.15 and e == pytest.approx(5.0)
    assert PoseSmoother(0.0)(0.1, 10.5, 5.0, 1.0, 0.0) == (10.5, 5.0)
