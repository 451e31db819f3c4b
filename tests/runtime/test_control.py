"""The control step: policy, shield, leg brake and motor command, as the daemon and the evaluation take it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from aquashield.core.contract import BRAKE_POWERS, CONTROL_PERIOD_S, DISCRETE_MOTOR_TABLE, LegBrake, LegBrakeState
from aquashield.core.index import Label, ShieldIndex
from aquashield.policies.reference import write_reference_policy
from aquashield.runtime.control import ControlStep, Source
from aquashield.runtime.guard import ShieldGuard
from aquashield.runtime.policy import Policy

from .test_guard_policy import _tree


@pytest.fixture
def policy(tmp_path) -> Policy:
    return Policy(write_reference_policy(tmp_path / "ref.onnx", True))


def _obs(bearing: float = 0.0) -> np.ndarray:
    obs = np.full(17, 1.0, np.float32)  # nothing in lidar range
    obs[15], obs[16] = 0.3, bearing
    return obs


def test_unshielded_the_policy_command_passes(policy):
    step = ControlStep(policy)
    cmd = step(_obs(), surge_mps=1.0)
    d = policy.decide(_obs())
    assert cmd.source is Source.POLICY and cmd.action == d.action and not cmd.braking
    assert np.array_equal(cmd.motors, DISCRETE_MOTOR_TABLE[d.action])
    assert cmd.verdict is None and cmd.policy_command() == d.action


def test_the_shield_replaces_a_forbidden_action_with_the_nearest_allowed_one(policy):
    straight = int(policy.decide(_obs()).action)
    index = ShieldIndex(Path("x"), "", "symbolic", [_tree("rule", [], forbidden=(straight,), n_outputs=7)])
    guard = ShieldGuard(index, discrete=True, motor_table=policy.motor_table)
    cmd = ControlStep(policy, guard)(_obs(), surge_mps=1.0)
    assert cmd.source is Source.PROPERTIES and cmd.replaced and cmd.action != straight
    assert cmd.verdict.in_force == ["rule"] and cmd.decision.action == straight
    assert np.array_equal(cmd.motors, policy.motor_table[cmd.action])
    assert guard.interventions == 1


def test_a_proven_region_lets_the_policy_pass(policy):
    index = ShieldIndex(Path("x"), "", "symbolic", [_tree("rule", [], forbidden=(0, 1, 2, 3), n_outputs=7,
                                                          bad=False)])
    guard = ShieldGuard(index, discrete=True, motor_table=policy.motor_table)
    cmd = ControlStep(policy, guard)(_obs(), surge_mps=1.0)
    assert cmd.source is Source.POLICY and cmd.verdict.in_force == []


@pytest.mark.parametrize("speed, periods", [(2.0, 30), (0.2, 0)])
def test_the_leg_brake_holds_until_the_boat_is_slow_or_its_time_is_up(policy, speed, periods):
    rule = LegBrake()
    step = ControlStep(policy, None, rule)
    step.new_target(math.radians(120))  # far off the bow: brake first
    got = []
    for _ in range(40):
        got.append(step(_obs(0.66), surge_mps=speed).source)
    assert got[:periods] == [Source.BRAKE] * periods  # 3 s at 10 Hz while the boat keeps its speed
    assert set(got[periods:]) == {Source.POLICY}
    step.new_target(math.radians(10))  # ahead: no brake
    assert step(_obs(), surge_mps=speed).source is Source.POLICY


def test_the_leg_brake_releases_as_soon_as_the_speed_is_down(policy):
    step = ControlStep(policy, None, LegBrake())
    step.new_target(-math.radians(150))
    speeds = [2.0, 1.5, 1.0, 0.6, 0.31, 0.3, 2.0]
    got = [step(_obs(), surge_mps=u) for u in speeds]
    assert [c.braking for c in got] == [True] * 5 + [False, False]  # released at 0.3 m/s, and stays released
    assert np.array_equal(got[0].motors, BRAKE_POWERS) and got[0].decision is None


def test_leg_brake_state_is_per_boat():
    brakes = LegBrakeState(LegBrake(max_s=0.25), n=3)
    brakes.start(np.array([0, 1]), np.radians([90.0, 10.0]))  # boat 2 gets no new target
    assert brakes.steps.tolist() == [0, -1, -1]
    surge = np.array([1.0, 1.0, 1.0])
    seen = []
    for _ in range(4):
        b = brakes.braking(surge)
        seen.append(b.tolist())
        brakes.advance(b)
    assert [s[0] for s in seen] == [True, True, True, False]  # 0.0, 0.1, 0.2 s < 0.25 s
    assert not any(s[1] or s[2] for s in seen) and brakes.steps[0] == -1
    assert CONTROL_PERIOD_S == 0.1


def test_label_is_the_index_files_own():
    assert [int(v) for v in Label] == [0, 1, 2, 3]
