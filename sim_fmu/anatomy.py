"""Collision anatomy: how a policy's boat collides, from the last seconds before each contact.

A policy flies ``episodes`` episodes of a scenario as :func:`~aquashield.sim_fmu.evaluate.evaluate_policy`
flies them (the runtime's control step, the vehicle's leg brake), and every collision is
recorded with the ``window_s`` seconds before it: pose, forward speed, yaw rate, the lidar,
the target's distance and bearing, the motor command and whether the leg brake held it. Each
collision is then described by

* where the hull met the obstacle (:class:`Contact`): the bearing, from the bow, of the nearest
  obstacle or wall at the contact step (the direction in which the scenario's clearance falls);
* how the boat was moving (:class:`Mode`), by the first rule that applies, in this order:
  drifting at rest, backing (net astern thrust), pivoting (the motors opposed), turning
  (yaw rate), closing head-on (under way, the obstacle ahead);
* which properties of the policy's shield index had their precondition hold at some step of
  the window (the observation inside one of the property's input boxes), and the nearest
  front ray (within 26 degrees of the bow) the lidar saw.

Thresholds are module constants, named where they are used.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import asdict, dataclass, field
from enum import Enum
from pathlib import Path

import numpy as np

from aquashield.core.contract import CONTROL_PERIOD_S, LEG_BRAKE, N_RAYS, RAY_ANGLES_DEG, LegBrake
from aquashield.runtime.lookahead import LookaheadConfig

FRONT_HALF_ANGLE_DEG = 26.0
"""Rays within this angle of the bow are the front rays (rays 5 to 9)."""
REST_SPEED_MPS = 0.3
"""Drifting: the forward speed stayed below this for the last ``REST_WINDOW_S``."""
REST_WINDOW_S = 2.0
TURN_RATE_DEG_S = 8.0
"""Turning: the mean |yaw rate| over the last second exceeded this."""
RECENT_S = 1.0
"""Backing, pivoting, turning are judged over the last second before the contact."""
REMEMBERED_WITHIN_M = 0.3
"""An echo this close to the hull at the contact counts as the obstacle seen by the lookahead."""
FRONT_SECTOR_DEG = 45.0
STERN_SECTOR_DEG = 135.0
"""Contact ahead within 45 degrees of the bow, astern beyond 135, beside in between."""

_FRONT_RAYS = [i for i, a in enumerate(RAY_ANGLES_DEG) if abs(a) <= FRONT_HALF_ANGLE_DEG + 1e-9]


class Contact(Enum):
    AHEAD = "ahead"
    BESIDE = "beside"
    ASTERN = "astern"


class Mode(Enum):
    DRIFTING = "drifting at rest"
    BACKING = "backing (net astern)"
    PIVOTING = "pivoting (motors opposed)"
    TURNING = "turning under way"
    HEAD_ON = "closing head-on"
    OTHER = "other"


@dataclass(frozen=True)
class Step:
    """One control step of the window before a collision (``t_s`` <= 0: seconds before contact)."""

    t_s: float
    north_m: float
    east_m: float
    heading_rad: float
    surge_mps: float
    yaw_rate_dps: float
    lidar_m: tuple[float, ...]
    target_distance_m: float
    target_bearing_deg: float
    motors: tuple[float, float]
    braking: bool
    in_force: tuple[str, ...]
    """Properties whose input box held the observation (their precondition held)."""


@dataclass(frozen=True)
class Collision:
    scenario: str
    seed: int
    episode: int
    contact: Contact
    contact_bearing_deg: float
    mode: Mode
    speed_mps: float
    """Forward speed at the contact step."""
    min_front_m: float
    """Nearest front-ray reading in the window."""
    properties: tuple[str, ...]
    """Properties whose precondition held at some step of the window."""
    window: list[Step] = field(repr=False)
    remembered: bool | None = None
    """With the lookahead layer: whether an echo it remembered lay within
    ``REMEMBERED_WITHIN_M`` of the hull at the contact (the obstacle had been seen); None without."""

    def as_json(self) -> dict:
        d = asdict(self)
        d["contact"], d["mode"] = self.contact.value, self.mode.value
        return d


def classify(window: list[Step], contact_bearing_deg: float) -> tuple[Contact, Mode]:
    """Where and how: the contact sector from its bearing off the bow, the motion mode by the
    module's rules, first match."""
    b = abs(contact_bearing_deg)
    contact = Contact.AHEAD if b <= FRONT_SECTOR_DEG else Contact.ASTERN if b > STERN_SECTOR_DEG else Contact.BESIDE
    recent = [s for s in window if s.t_s > -RECENT_S] or window[-1:]
    rest = [s for s in window if s.t_s > -REST_WINDOW_S] or window[-1:]
    if max(abs(s.surge_mps) for s in rest) < REST_SPEED_MPS:
        return contact, Mode.DRIFTING
    if np.mean([s.motors[0] + s.motors[1] for s in recent]) < 0.0 and contact is not Contact.AHEAD:
        return contact, Mode.BACKING
    if np.mean([s.motors[0] * s.motors[1] < 0.0 for s in recent]) >= 0.5:
        return contact, Mode.PIVOTING
    if np.mean([abs(s.yaw_rate_dps) for s in recent]) > TURN_RATE_DEG_S:
        return contact, Mode.TURNING
    if contact is Contact.AHEAD:
        return contact, Mode.HEAD_ON
    return contact, Mode.OTHER


def contact_bearing_deg(scenario, layout: tuple[int, int], north_m: float, east_m: float, heading_rad: float,
                        step_m: float = 0.05) -> float:
    """Bearing from the bow (degrees, + to starboard) of the nearest obstacle or wall: against the
    gradient of the scenario's clearance at the hull's centre (central differences)."""
    n = np.array([north_m + step_m, north_m - step_m, north_m, north_m])
    e = np.array([east_m, east_m, east_m + step_m, east_m - step_m])
    c = scenario.point_clearance(n, e, layout)
    gn, ge = c[0] - c[1], c[2] - c[3]
    if gn == 0.0 and ge == 0.0:
        return float("nan")
    towards = math.atan2(-ge, -gn)
    return math.degrees(math.remainder(towards - heading_rad, 2 * math.pi))


def collision_anatomy(policy: str | Path, scenario="test", episodes: int = 300, seed: int = 0,
                      shield: str | Path | None = None, window_s: float = 3.0,
                      leg_brake: LegBrake | None = LEG_BRAKE, progress: bool = False,
                      lookahead: LookaheadConfig | None = None) -> dict:
    """Flies ``episodes`` episodes (unshielded, or behind ``shield`` and/or the ``lookahead``
    layer, as :func:`~aquashield.sim_fmu.evaluate.evaluate_policy` flies them) and describes
    every collision; returns the outcome counts and the collisions (:class:`Collision`)."""
    from tqdm import tqdm

    from aquashield.core.index import load_index
    from aquashield.runtime.control import ControlStep
    from aquashield.runtime.guard import ShieldGuard
    from aquashield.runtime.lookahead import Lookahead
    from aquashield.runtime.policy import Policy
    from aquashield.sim_fmu.evaluate import fly_episode, policy_env

    pol = Policy(policy)
    index_path = Path(shield) if shield is not None else Path(policy).with_suffix(".shield")
    index = load_index(index_path, pol.sha256) if index_path.is_file() else None
    guard = None
    if shield is not None:
        guard = ShieldGuard.for_policy(index, pol)
    look = None if lookahead is None or not lookahead.enabled else Lookahead(lookahead)
    step = ControlStep(pol, guard, lookahead=look)
    env = policy_env(pol, scenario, leg_brake)
    task, sc = env.task, env.scenario
    range_m, dmax = sc.sensors.lidar_range_m, sc.distance_normaliser_m
    keep = max(1, round(window_s / CONTROL_PERIOD_S))
    outcomes: Counter = Counter()
    collisions: list[Collision] = []
    try:
        obs, info = env.reset(seed=seed)
        for ep in tqdm(range(episodes), desc=f"anatomy {Path(policy).name} on {sc.name}", disable=not progress):
            if look is not None and not info["kept_pose"]:
                look.clear()
            window: deque = deque(maxlen=keep)
            state = {"k": 0, "heading": float(task._heading[0])}

            def record(o, motors, braking, window=window, state=state):
                heading = float(task._heading[0])
                yaw_rate = math.degrees(math.remainder(heading - state["heading"], 2 * math.pi)) / CONTROL_PERIOD_S
                state["heading"] = heading
                window.append(_step(state["k"], task, o, range_m, dmax, yaw_rate, motors, braking, index))
                state["k"] += 1

            outcome, _ = fly_episode(env, step, obs, info["braking"], Counter(), on_step=record)
            outcomes[outcome] += 1
            if outcome == "collisions":
                collisions.append(_describe(sc, task, list(window), state["k"], seed, ep, look))
            obs, info = env.reset()
    finally:
        env.close()
    return {"policy": str(policy), "scenario": sc.name, "seed": seed, "episodes": episodes,
            "shielded": shield is not None, "lookahead": look is not None,
            **{k: outcomes[k] for k in ("reached", "collisions", "timeouts")},
            "collisions_described": collisions}


def _step(k: int, task, obs: np.ndarray, range_m: float, dmax: float, yaw_rate_dps: float,
          motors, braking: bool, index) -> Step:
    x = obs.astype(float)
    in_force = ()
    if index is not None:  # a recurrent policy's properties are over (observation, state): not judged here
        pt = x.tolist()
        in_force = tuple(t.property for t in index.trees if len(t.roots[0][0]) == len(pt) and t.contains(pt))
    return Step(k * CONTROL_PERIOD_S, float(task._north[0]), float(task._east[0]), float(task._heading[0]),
                float(task._surge[0]), yaw_rate_dps, tuple(float(v) * range_m for v in x[:N_RAYS]),
                float(x[N_RAYS]) * dmax, float(x[N_RAYS + 1]) * 180.0, (float(motors[0]), float(motors[1])),
                bool(braking), in_force)


def _describe(sc, task, window: list[Step], k_end: int, seed: int, episode: int, look) -> Collision:
    t_end = k_end * CONTROL_PERIOD_S
    window = [Step(**{**asdict(s), "t_s": round(s.t_s - t_end, 6)}) for s in window]
    layout = tuple(int(v) for v in task.layouts[0])
    bearing = contact_bearing_deg(sc, layout, float(task._north[0]), float(task._east[0]), float(task._heading[0]))
    contact, mode = classify(window, bearing)
    front = min((min(s.lidar_m[i] for i in _FRONT_RAYS) for s in window), default=float("nan"))
    props = tuple(sorted({p for s in window for p in s.in_force}))
    remembered = None
    if look is not None:
        pose = (float(task._north[0]), float(task._east[0]), float(task._heading[0]), 0.0, 0.0, 0.0, 0.0, 0.0)
        remembered = look.clearance_at(pose) <= REMEMBERED_WITHIN_M
    return Collision(sc.name, seed, episode, contact, bearing, mode, float(task._surge[0]), front, props, window,
                     remembered)


def summary(results: list[dict]) -> dict:
    """Counts over several :func:`collision_anatomy` results: per mode, per contact sector, and
    how many collisions had a property's precondition hold in their window."""
    cols = [c for r in results for c in r["collisions_described"]]
    return {"episodes": sum(r["episodes"] for r in results), "collisions": len(cols),
            "by_mode": {m.value: sum(c.mode is m for c in cols) for m in Mode},
            "by_contact": {s.value: sum(c.contact is s for c in cols) for s in Contact},
            "property_in_force": sum(bool(c.properties) for c in cols),
            "remembered": sum(bool(c.remembered) for c in cols),
            "front_ray_within_3_5_m": sum(c.min_front_m < 3.5 for c in cols)}
