"""One control step: observation, policy, shield, leg brake, motor command.

:class:`ControlStep` is the decision the boat takes every control period, the same wherever
it is taken: in the onboard daemon (from the filtered estimate, over MAVLink), in
``aquashield evaluate`` (from the simulator's exact observation) and in the environments'
leg brake (:class:`~aquashield.core.contract.LegBrakeState`, which this step holds for one
boat). It does no I/O and keeps no clock: the caller gives it the observation, the
observation's uncertainty box and the forward speed, and gets a :class:`Command`.

In order:

1. a new target (:meth:`ControlStep.new_target`) resets the recurrent state and judges the leg
   brake by the target's bearing;
2. while the leg brake holds (at the forward speed given), both motors go full astern and no
   policy decision is taken (:class:`~aquashield.core.contract.LegBrake`);
3. otherwise the policy decides on the observation, and the shield guard, when there is one,
   replaces a forbidden action by checking the observation's uncertainty box against the index
   (:class:`~aquashield.runtime.guard.ShieldGuard`);
4. a discrete action becomes its motor powers through the policy's own action table.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

import numpy as np

from aquashield.core.contract import BRAKE_POWERS, LegBrake, LegBrakeState
from aquashield.runtime.guard import ShieldGuard, Verdict
from aquashield.runtime.policy import Decision, Policy

_BRAKE = np.asarray(BRAKE_POWERS, np.float64)
_BRAKE.flags.writeable = False


class Source(Enum):
    """Which part of the step chose the command."""

    BRAKE = "brake"
    """The leg brake: both motors full astern."""
    POLICY = "policy"
    """The policy's own command (the shield, if any, let it pass)."""
    SHIELD = "shield"
    """The shield replaced the policy's command."""


@dataclass(frozen=True)
class Command:
    """What one control step sends to the motors, and why."""

    motors: np.ndarray
    """(left, right) motor powers in [-1, 1]."""
    source: Source
    action: int | None = None
    """A discrete policy's action (after the shield); None for a continuous policy or the brake."""
    decision: Decision | None = None
    """The policy's own decision; None while braking."""
    verdict: Verdict | None = None
    """The shield's verdict; None without a shield or while braking."""

    @property
    def braking(self) -> bool:
        return self.source is Source.BRAKE

    @property
    def replaced(self) -> bool:
        return self.source is Source.SHIELD

    def policy_command(self) -> int | np.ndarray:
        """The command in the policy's own terms: the action index, or the motor powers (float32)."""
        return self.action if self.action is not None else self.motors.astype(np.float32)


class ControlStep:
    """The control step of one boat: ``policy``, behind ``guard`` (None: unshielded), with the
    leg brake ``leg_brake`` (None: none)."""

    def __init__(self, policy: Policy, guard: ShieldGuard | None = None, leg_brake: LegBrake | None = None):
        self.policy = policy
        self.guard = guard
        self.brake = None if leg_brake is None else LegBrakeState(leg_brake, 1)
        self.timing_s = (0.0, 0.0)
        """Seconds the last :meth:`decide` spent in the policy and in the shield."""

    def new_target(self, bearing_rad: float) -> None:
        """A new target at ``bearing_rad`` off the bow: the recurrent state starts afresh and the
        leg brake is judged."""
        self.policy.reset()
        if self.brake is not None:
            self.brake.start(0, bearing_rad)

    def braking(self, surge_mps: float) -> bool:
        """Whether this period brakes at forward speed ``surge_mps`` (for a new target far off the bow)."""
        return self.brake is not None and self.brake.braking_one(0, surge_mps)

    def __call__(self, obs: np.ndarray, surge_mps: float, box: Callable[[], tuple] | None = None) -> Command:
        """The command for this period at observation ``obs`` (float32, the contract's) and forward
        speed ``surge_mps``; ``box()`` gives the observation's uncertainty box (lo, hi), computed
        only when the shield checks (None: the point ``obs``)."""
        if self.brake is not None:
            brake = self.brake.braking_one(0, surge_mps)
            self.brake.advance_one(0, brake)
            if brake:
                return Command(_BRAKE, Source.BRAKE)
        return self.decide(obs, box)

    def decide(self, obs: np.ndarray, box: Callable[[], tuple] | None = None) -> Command:
        """The policy's command at ``obs``, through the shield when there is one (no leg brake);
        ``box`` as for :meth:`__call__`, its time counted in the shield's."""
        pol = self.policy
        t0 = time.perf_counter()
        state = pol.state_vector() if self.guard is not None else None
        d = pol.decide(obs)
        t1 = time.perf_counter()
        action = d.action if pol.discrete else None
        motors = d.motors
        if self.guard is None:
            self.timing_s = (t1 - t0, 0.0)
            return Command(np.asarray(motors, np.float64), Source.POLICY, action, d)
        box_lo, box_hi = (obs, obs) if box is None else box()
        command, verdict = self.guard.apply(d, obs, box_lo, box_hi, state)
        self.timing_s = (t1 - t0, time.perf_counter() - t1)
        if pol.discrete:
            action, motors = int(command), pol.motor_table[command]
        else:
            motors = command
        source = Source.SHIELD if verdict.replaced else Source.POLICY
        return Command(np.asarray(motors, np.float64), source, action, d, verdict)
