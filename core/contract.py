"""The observation and action contracts: the one implementation every component uses.

The environment, the verifier's properties and the onboard runtime all read these
definitions; nothing else in the project builds an observation. The module needs
only NumPy.

Observation (17 float32):
  ``obs[0..14]``  lidar ranges / max range, clipped to [0, 1], left to right: ray ``i``
                  points +90 deg - i*180/14 deg from the bow (i=0 port abeam, i=7 dead
                  ahead, i=14 starboard abeam);
  ``obs[15]``     target distance / distance normaliser (arena diagonal by default),
                  clipped to [0, 1];
  ``obs[16]``     target bearing relative to the heading / pi, in [-1, 1], positive when
                  the target lies to starboard.

Actions: discrete index 0..6 = Strong Right, Right, Weak Right, Straight, Weak Left,
Left, Strong Left, mapped by :data:`DISCRETE_MOTOR_TABLE` to (left, right) motor power;
continuous = (left, right) motor power in [-1, 1] (negative: astern). Each policy
declares the range it commands in its ONNX metadata: [-1, 1] for this project's policies,
[0, 1] for the paper's forward-only ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum, IntEnum

import numpy as np

N_RAYS = 15
N_OBS = N_RAYS + 2
OBS_DISTANCE = N_RAYS
OBS_BEARING = N_RAYS + 1
RAY_ANGLES_DEG = tuple(90.0 - i * 180.0 / (N_RAYS - 1) for i in range(N_RAYS))
"""Ray directions from the bow, positive to port (the contract's left-to-right order)."""

OBS_LOW = np.array([0.0] * (N_RAYS + 1) + [-1.0], np.float32)
OBS_HIGH = np.ones(N_OBS, np.float32)


class ActionMode(Enum):
    DISCRETE = "discrete"
    """Seven steering actions (value-based agents)."""
    CONTINUOUS = "continuous"
    """Two motor powers in [-1, 1] (policy-gradient agents)."""


class Action(IntEnum):
    STRONG_RIGHT = 0
    RIGHT = 1
    WEAK_RIGHT = 2
    STRAIGHT = 3
    WEAK_LEFT = 4
    LEFT = 5
    STRONG_LEFT = 6


DISCRETE_MOTOR_TABLE = np.array([
    [1.00, -1.00],  # Strong Right: pivot, inner (starboard) motor full astern (1.0 m/s, 20 deg/s)
    [1.00, 0.00],   # Right: inner motor stopped (1.9 m/s, 15 deg/s)
    [1.00, 0.65],   # Weak Right (2.4 m/s, 10 deg/s)
    [1.00, 1.00],   # Straight, full ahead (3.0 m/s)
    [0.65, 1.00],   # Weak Left
    [0.00, 1.00],   # Left
    [-1.00, 1.00],  # Strong Left: pivot, inner (port) motor full astern
], np.float64)
"""(left, right) motor power of each discrete action; turning right means more port thrust.

The hull's yaw rate saturates near 20 deg/s (its quadratic yaw damping), so the turns
differ mostly in speed: the pivot turns sail a 2.8 m radius at 1 m/s, the plain turns
7 m at 1.9 m/s (steady values in calm water, ``aquashield.sim_fmu.baseline.action_kinematics``).
Braking in the tight turn is what lets a boat at 3 m/s avoid a wall 5 m ahead (the table's
first version, with the inner motor at -0.6, turned wider: docs/environments.md)."""


def wrap_pi(angle_rad: np.ndarray) -> np.ndarray:
    """Maps angles to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def target_geometry(north_m: np.ndarray, east_m: np.ndarray, heading_rad: np.ndarray,
                    target_north_m: np.ndarray, target_east_m: np.ndarray,
                    out: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Distance (m) and bearing relative to the heading (rad, in [-pi, pi), + to starboard)
    of the target; ``out`` = (distance, bearing) buffers to fill instead of allocating."""
    dist, bear = out if out is not None else (np.empty(np.shape(north_m)), np.empty(np.shape(north_m)))
    dn = np.subtract(target_north_m, north_m)
    de = np.subtract(target_east_m, east_m)
    np.hypot(dn, de, out=dist)
    np.arctan2(de, dn, out=bear)
    bear -= heading_rad
    bear += math.pi
    np.remainder(bear, 2.0 * math.pi, out=bear)
    bear -= math.pi
    return dist, bear


def build_observation(lidar_m: np.ndarray, lidar_range_m: float, distance_m: np.ndarray,
                      bearing_rad: np.ndarray, distance_max_m: float,
                      out: np.ndarray | None = None) -> np.ndarray:
    """The contract's observation for a batch: lidar ``(N, 15)`` in metres, distance and
    bearing ``(N,)``; returns (or fills) an ``(N, 17)`` float32 array."""
    if lidar_m.ndim != 2 or lidar_m.shape[1] != N_RAYS:
        raise ValueError(f"lidar_m.shape={lidar_m.shape}; expected (N, {N_RAYS}) ranges in metres")
    if out is None:
        out = np.empty((lidar_m.shape[0], N_OBS), np.float32)
    np.multiply(lidar_m, 1.0 / lidar_range_m, out=out[:, :N_RAYS], casting="unsafe")
    np.multiply(distance_m, 1.0 / distance_max_m, out=out[:, OBS_DISTANCE], casting="unsafe")
    np.multiply(bearing_rad, 1.0 / math.pi, out=out[:, OBS_BEARING], casting="unsafe")
    np.minimum(out, OBS_HIGH, out=out)
    np.maximum(out, OBS_LOW, out=out)
    return out


def motor_powers(action: np.ndarray, mode: ActionMode, table: np.ndarray = DISCRETE_MOTOR_TABLE) -> np.ndarray:
    """(N, 2) motor powers for a batch of actions, validated against the contract;
    discrete actions index ``table`` (a policy may carry its own, see
    :func:`check_motor_table`)."""
    a = np.asarray(action)
    if mode is ActionMode.DISCRETE:
        if a.dtype.kind not in "iu":
            raise ValueError(f"discrete actions must be integers in 0..6, got dtype {a.dtype}")
        a = a.reshape(-1)
        try:
            if a.size and a.min() < 0:
                raise IndexError
            return table.take(a, axis=0)
        except IndexError:
            raise ValueError(f"discrete action out of range: {a[(a < 0) | (a > 6)]}; "
                             "valid actions are 0..6") from None
    a = a.astype(np.float64, copy=False).reshape(-1, 2)
    if not np.isfinite(a).all():
        raise ValueError(f"continuous action contains non-finite values: {a[~np.isfinite(a).all(1)]}; "
                         "motor powers must be numbers in [-1, 1]")
    return np.clip(a, -1.0, 1.0)


def check_motor_table(table) -> np.ndarray:
    """A discrete motor table as a (7, 2) float64 array of powers in [-1, 1], or ValueError."""
    t = np.asarray(table, np.float64)
    if t.shape != DISCRETE_MOTOR_TABLE.shape or not np.isfinite(t).all() or np.abs(t).max() > 1.0:
        raise ValueError(f"motor table {t.tolist()} is not 7 (left, right) pairs of powers in [-1, 1]")
    return t


BRAKE_POWERS = (-1.0, -1.0)
"""(left, right) motor power of the leg brake: both motors full astern."""

STOP_SPEED_MPS = 0.1
"""The shield's stop holds both motors full astern until the forward speed is this low."""


def stop_powers(surge_mps: float, stop_speed_mps: float = STOP_SPEED_MPS) -> tuple[float, float]:
    """(left, right) motor power of the shield's stop at forward speed ``surge_mps``: full astern
    while the boat still makes way ahead, then both motors at zero (hold)."""
    return BRAKE_POWERS if surge_mps > stop_speed_mps else (0.0, 0.0)


@dataclass(frozen=True)
class LegBrake:
    """Stop before a sharp leg: the vehicle's rule for a new target far off the bow.

    When a new target lies more than ``angle_deg`` off the bow (``|bearing|``), both motors go
    full astern until the forward speed over ground has fallen to ``stop_speed_mps`` or
    ``max_s`` has passed, and only then does the policy steer. The policy's turns keep the
    speed they start with (its pivot sails a 2.8 m radius at 1 m/s, entered from 3 m/s it
    sweeps much wider), and after a reached target the next one often lies behind the boat.
    ArduPilot Rover handles the same case with its pivot turn (``WP_PIVOT_ANGLE``, 60 degrees by
    default): a skid-steered vehicle stops at a corner sharper than that angle before it
    turns. The simulator (:class:`aquashield.sim_fmu.nav.NavTask`), the evaluation and the onboard daemon
    all apply this one rule; while it brakes no policy decision is taken, so the shield has
    nothing to check."""

    angle_deg: float = 60.0
    """Brake for a new target more than this far off the bow (degrees, 0-180; 180 = never)."""
    stop_speed_mps: float = 0.3
    """Release the brake once the forward speed over ground is this low (m/s)."""
    max_s: float = 3.0
    """Release the brake after this long whatever the speed (a current may hold the boat's
    speed over ground above ``stop_speed_mps``)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.angle_deg) and 0.0 <= self.angle_deg <= 180.0):
            raise ValueError(f"leg brake angle_deg={self.angle_deg!r} must be in 0..180 degrees (180 turns it off)")
        if not (math.isfinite(self.stop_speed_mps) and self.stop_speed_mps >= 0.0):
            raise ValueError(f"leg brake stop_speed_mps={self.stop_speed_mps!r} must be a speed >= 0 m/s")
        if not (math.isfinite(self.max_s) and self.max_s >= 0.0):
            raise ValueError(f"leg brake max_s={self.max_s!r} must be a duration >= 0 s")

    def wanted(self, bearing_rad: float | np.ndarray) -> bool | np.ndarray:
        """Whether a new target at this bearing from the bow asks for the brake."""
        return np.abs(bearing_rad) > math.radians(self.angle_deg)

    def holds(self, surge_mps: float | np.ndarray, elapsed_s: float | np.ndarray) -> bool | np.ndarray:
        """Whether a brake applied for ``elapsed_s`` so far still holds at forward speed ``surge_mps``
        (floats: a bool, without numpy's overhead; arrays: per element)."""
        if isinstance(surge_mps, float) and isinstance(elapsed_s, float):
            return surge_mps > self.stop_speed_mps and elapsed_s < self.max_s
        return (np.asarray(surge_mps) > self.stop_speed_mps) & (np.asarray(elapsed_s) < self.max_s)


LEG_BRAKE = LegBrake()
"""The leg brake the vehicle flies with: the defaults above."""

CONTROL_PERIOD_S = 0.1
"""One policy decision every 0.1 s (10 Hz): in training, in evaluation and on the boat."""


class LegBrakeState:
    """The leg brake in progress for ``n`` boats, advanced once a control period.

    :meth:`start` is called when a boat gets a new target (the brake is wanted or not, by its
    bearing); :meth:`braking` says which boats brake in this period (the rule still holds at
    their forward speed after the periods already braked); :meth:`advance` counts the period.
    The simulator's task (``n`` boats) and the onboard daemon's control step (one boat) keep
    their brakes in this one object."""

    def __init__(self, rule: LegBrake, n: int = 1, period_s: float = CONTROL_PERIOD_S):
        self.rule = rule
        self.period_s = period_s
        self.steps = np.full(n, -1, np.int64)
        """Control periods each boat has braked for its current target; -1: not braking."""

    def start(self, boats, bearing_rad) -> None:
        """New targets for ``boats`` (an index, indices or a mask) at ``bearing_rad`` off the bow."""
        self.steps[boats] = np.where(self.rule.wanted(bearing_rad), 0, -1)

    def cancel(self, boats) -> None:
        self.steps[boats] = -1

    def braking(self, surge_mps: float | np.ndarray) -> np.ndarray:
        """Per boat, whether this period brakes, at forward speed ``surge_mps``."""
        return (self.steps >= 0) & self.rule.holds(surge_mps, self.steps * self.period_s)

    def advance(self, brake: np.ndarray) -> None:
        """Counts a period in which ``brake`` (from :meth:`braking`) said who braked; a brake that
        was released stays released."""
        self.steps[brake] += 1
        self.steps[~brake] = -1

    def braking_one(self, boat: int, surge_mps: float) -> bool:
        """:meth:`braking` for one boat, in Python floats (a control cycle's fast path)."""
        steps = int(self.steps[boat])
        return steps >= 0 and bool(self.rule.holds(float(surge_mps), steps * self.period_s))

    def advance_one(self, boat: int, brake: bool) -> None:
        """:meth:`advance` for one boat."""
        self.steps[boat] = self.steps[boat] + 1 if brake else -1


PWM_MIN, PWM_TRIM, PWM_MAX = 1100, 1500, 1900
"""RC/servo PWM (µs) for motor power -1 (full astern), 0 and +1 (full ahead): ArduPilot's RC
defaults, used by the SITL, the onboard runtime and the JSON physics backend."""


def pwm_to_power(pwm: float, lo: float = PWM_MIN, trim: float = PWM_TRIM, hi: float = PWM_MAX) -> float:
    """Motor power in [-1, 1] of a PWM value, linear on each side of ``trim``."""
    span = max(hi - trim, 1.0) if pwm >= trim else max(trim - lo, 1.0)
    return float(np.clip((pwm - trim) / span, -1.0, 1.0))


def power_to_pwm(power: float, lo: float = PWM_MIN, trim: float = PWM_TRIM, hi: float = PWM_MAX) -> int:
    """The PWM value of a motor power (clipped to [-1, 1]); the inverse of :func:`pwm_to_power`."""
    p = float(np.clip(power, -1.0, 1.0))
    return round(trim + p * ((hi - trim) if p >= 0 else (trim - lo)))
