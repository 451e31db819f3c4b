"""One control step: observation, policy, shield, leg brake, motor command.

:class:`ControlStep` is the decision the boat takes every control period, the same wherever
it is taken: in the onboard daemon (from the filtered estimate, over MAVLink), in
``aquashield evaluate`` (from the simulator's exact observation) and in the environments'
leg brake (:class:`~aquashield.core.contract.LegBrakeState`, which this step holds for one
boat). It does no I/O and keeps no clock: the caller gives it the observation, the
observation's uncertainty box, the forward speed and, for the lookahead layer, the
:class:`~aquashield.runtime.lookahead.Vehicle` (the filter's state and the lidar in metres),
and gets a :class:`Command`.

In order:

1. a new target (:meth:`ControlStep.new_target`) resets the recurrent state and judges the leg
   brake by the target's bearing;
2. the lookahead layer, when there is one, remembers the lidar's echoes (every period, the
   leg brake's too);
3. while the leg brake holds (at the forward speed given), both motors go full astern and no
   policy decision is taken (:class:`~aquashield.core.contract.LegBrake`);
4. otherwise the policy decides on the observation, and the shield's layers judge it in turn:

   a. the *properties* (:class:`~aquashield.runtime.guard.ShieldGuard`): the observation's
      uncertainty box is checked against the verifier's index, and a forbidden action is
      replaced; where every action is forbidden, the boat stops;
   b. the *lookahead* (:class:`~aquashield.runtime.lookahead.Lookahead`): the command is flown
      ahead with the boat's model against the remembered obstacles and the water seen free,
      and one that is not clear is replaced by the nearest clear command that the properties
      in force also allow: a discrete policy's own actions first, then the :data:`ESCAPES`
      (for a continuous policy, the discrete action table's commands and the escapes); where
      none is clear, the stop, unless another candidate keeps more clearance;

5. a discrete action becomes its motor powers through the policy's own action table.

The stop (:func:`~aquashield.core.contract.stop_powers`) is both motors full astern while the
boat makes way ahead, then both at zero.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

import numpy as np

from aquashield.core.contract import BRAKE_POWERS, DISCRETE_MOTOR_TABLE, LegBrake, LegBrakeState, stop_powers
from aquashield.runtime.guard import ShieldGuard, Verdict
from aquashield.runtime.lookahead import Look, Lookahead, Vehicle
from aquashield.runtime.policy import Decision, Policy

_BRAKE = np.asarray(BRAKE_POWERS, np.float64)
_BRAKE.flags.writeable = False


class Source(Enum):
    """Which part of the step chose the command."""

    BRAKE = "brake"
    """The leg brake: both motors full astern."""
    POLICY = "policy"
    """The policy's own command (the shield, if any, let it pass)."""
    PROPERTIES = "properties"
    """The properties' layer replaced the policy's command by one they allow."""
    LOOKAHEAD = "lookahead"
    """The lookahead layer replaced the command by a clear one."""
    STOP = "stop"
    """The shield stopped the boat: no action obeys the properties, or no command is clear."""


SHIELD_LAYERS = (Source.PROPERTIES, Source.LOOKAHEAD, Source.STOP)
"""The sources that mean the shield replaced the policy's command."""

ESCAPES = np.array([(-1.0, -1.0), (-1.0, 0.0), (0.0, -1.0), (0.0, 0.0)])
"""Commands the lookahead may take beyond the policy's own (full astern, astern turns, motors
off): the way out of a tight spot for a policy whose actions all go ahead; astern, the free
space decides where the hull may go."""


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
    """The properties' verdict; None without an index or while braking."""
    look: Look | None = None
    """The lookahead's judgement of the command that the properties let pass; None without the
    layer, without a vehicle state or while braking."""

    @property
    def braking(self) -> bool:
        return self.source is Source.BRAKE

    @property
    def replaced(self) -> bool:
        return self.source in SHIELD_LAYERS

    def policy_command(self) -> int | np.ndarray:
        """The command in the policy's own terms: the action index, or the motor powers (float32)."""
        return self.action if self.action is not None else self.motors.astype(np.float32)


class ControlStep:
    """The control step of one boat: ``policy``, behind the properties' ``guard`` (None: none)
    and the ``lookahead`` layer (None: none), with the leg brake ``leg_brake`` (None: none)."""

    def __init__(self, policy: Policy, guard: ShieldGuard | None = None, leg_brake: LegBrake | None = None,
                 lookahead: Lookahead | None = None):
        self.policy = policy
        self.guard = guard
        self.lookahead = lookahead
        self.brake = None if leg_brake is None else LegBrakeState(leg_brake, 1)
        self.timing_s = (0.0, 0.0)
        """Seconds the last :meth:`decide` spent in the policy and in the shield (both layers)."""
        self.sources: Counter[Source] = Counter()
        """Commands taken so far, by the part of the step that chose them."""
        self.last_motors = np.zeros(2)
        """The motor powers of the last command."""
        lo, hi = policy.motor_range or (-1.0, 1.0)
        self._escapes = np.unique(np.clip(ESCAPES, lo, hi), axis=0)
        table = np.vstack([DISCRETE_MOTOR_TABLE, ESCAPES])
        self._candidates = np.unique(np.clip(table, lo, hi), axis=0)
        """A continuous policy's candidates for the lookahead's repair: the action table's
        commands and the escapes."""

    def new_target(self, bearing_rad: float) -> None:
        """A new target at ``bearing_rad`` off the bow: the recurrent state starts afresh and the
        leg brake is judged."""
        self.policy.reset()
        if self.brake is not None:
            self.brake.start(0, bearing_rad)

    def braking(self, surge_mps: float) -> bool:
        """Whether this period brakes at forward speed ``surge_mps`` (for a new target far off the bow)."""
        return self.brake is not None and self.brake.braking_one(0, surge_mps)

    def __call__(self, obs: np.ndarray, surge_mps: float, box: Callable[[], tuple] | None = None,
                 vehicle: Vehicle | None = None) -> Command:
        """The command for this period at observation ``obs`` (float32, the contract's) and forward
        speed ``surge_mps``; ``box()`` gives the observation's uncertainty box (lo, hi), computed
        only when the properties are checked (None: the point ``obs``); ``vehicle`` feeds the
        lookahead layer (None: the layer is skipped this period)."""
        if self.brake is not None:
            brake = self.brake.braking_one(0, surge_mps)
            self.brake.advance_one(0, brake)
            if brake:
                return self.braked(vehicle)
        if self.lookahead is not None and vehicle is not None:
            self.lookahead.observe(vehicle)
        return self.decide(obs, box, vehicle, observed=True, surge_mps=surge_mps)

    def braked(self, vehicle: Vehicle | None = None) -> Command:
        """A period of the leg brake (decided here, or by a simulator that flies it): both motors
        full astern, counted, and the vehicle's scan remembered."""
        if self.lookahead is not None and vehicle is not None:
            self.lookahead.observe(vehicle)
        return self._taken(Command(_BRAKE, Source.BRAKE))

    def decide(self, obs: np.ndarray, box: Callable[[], tuple] | None = None, vehicle: Vehicle | None = None,
               observed: bool = False, surge_mps: float | None = None) -> Command:
        """The policy's command at ``obs``, through the shield's layers (no leg brake); ``box`` and
        ``vehicle`` as for :meth:`__call__`, their time counted in the shield's. ``observed``: the
        vehicle's scan is already remembered (by :meth:`__call__`). ``surge_mps``, the forward
        speed, sets the stop's motors where the vehicle does not (None: the vehicle's, else full
        astern)."""
        pol = self.policy
        t0 = time.perf_counter()
        state = pol.state_vector() if self.guard is not None else None
        d = pol.decide(obs)
        t1 = time.perf_counter()
        action = d.action if pol.discrete else None
        motors = np.asarray(d.motors, np.float64)
        source, verdict, look = Source.POLICY, None, None
        if self.guard is not None:
            box_lo, box_hi = (obs, obs) if box is None else box()
            command, verdict = self.guard.apply(d, obs, box_lo, box_hi, state)
            if verdict.blocked:
                surge = float(vehicle.state[3]) if vehicle is not None else surge_mps
                stop = stop_powers(float("inf") if surge is None else surge)
                source, action, motors = Source.STOP, None, np.asarray(stop, np.float64)
            elif verdict.replaced:
                source = Source.PROPERTIES
                if pol.discrete:
                    action, motors = int(command), np.asarray(pol.motor_table[command], np.float64)
                else:
                    motors = np.asarray(command, np.float64)
        if self.lookahead is not None and vehicle is not None:
            if not observed:
                self.lookahead.observe(vehicle)
            if source is not Source.STOP:
                look = self.lookahead.look(vehicle.state, motors)
                if not look.clear:
                    source, action, motors = self._clear_command(d, action, motors, verdict, vehicle)
        self.timing_s = (t1 - t0, time.perf_counter() - t1)
        return self._taken(Command(motors, source, action, d, verdict, look))

    def _taken(self, command: Command) -> Command:
        self.sources[command.source] += 1
        self.last_motors = command.motors
        if self.lookahead is not None:
            self.lookahead.commanded(command.motors)
        return command

    def _clear_command(self, d: Decision, action: int | None, motors: np.ndarray, verdict: Verdict | None,
                       vehicle: Vehicle) -> tuple[Source, int | None, np.ndarray]:
        """The lookahead's repair of a command that is not clear: the nearest clear command that
        the properties in force allow (ties: the higher Q value); where none is clear, the stop,
        unless another candidate keeps more clearance along its path, which is then taken."""
        pol = self.policy
        if pol.discrete:
            table = np.asarray(pol.motor_table, np.float64)
            options = [(a, table[a]) for a in range(len(table))
                       if a != action and (verdict is None or verdict.allows(a))]
            q = np.asarray(d.q, np.float64)
            key = [(0, round(float(np.linalg.norm(m - motors)), 9), -float(q[a])) for a, m in options]
            escapes = [(None, m) for m in self._escapes if not np.allclose(m, motors)]  # after the policy's own
            options += escapes
            key += [(1, round(float(np.linalg.norm(m - motors)), 9), 0.0) for _, m in escapes]
        else:
            options = [(None, m) for m in self._candidates
                       if not np.allclose(m, motors) and (verdict is None or verdict.allows(m))]
            key = [(0, round(float(np.linalg.norm(m - motors)), 9), 0.0) for _, m in options]
        state = vehicle.state
        stop = self.lookahead.look(state, None)
        best = (Source.STOP, None, np.asarray(stop_powers(float(state[3]))))
        best_gap = np.inf if stop.clear else _kept(stop)  # the stop is the fallback, a clear command comes first
        for i in sorted(range(len(options)), key=key.__getitem__):
            a, m = options[i]
            look = self.lookahead.look(state, m)
            if look.clear:
                return Source.LOOKAHEAD, a, m
            if _kept(look) > best_gap:  # none clear: the one keeping the most clearance, the stop on ties
                best_gap, best = _kept(look), (Source.LOOKAHEAD, a, m)
        return best


def _kept(look: Look) -> float:
    """The clearance a path that is not clear keeps, for choosing the least bad: none for one
    into water not seen free."""
    return 0.0 if look.unknown else look.clearance_m
