"""Success rate of an ONNX policy on a scenario, as the shipped policies' provenance records it.

The policy (through the runtime's :class:`~aquashield.runtime.policy.Policy`, the code that flies it) drives
:class:`~aquashield.sim_fmu.env.AquaticNavEnv` for ``episodes`` episodes from ``seed``; an episode ends at
its target, at a collision or at the time limit, and ``reset()`` then starts the next one
(after a success the boat keeps its pose and speed and gets a new target, the paper's
protocol; after a failure it starts afresh). The recurrent state is zeroed
at every new target. A discrete policy's actions map to motor powers through the table in
its own metadata, as the runtime flies them. A new target far off the bow is preceded by the
vehicle's leg brake (:class:`~aquashield.core.contract.LegBrake`), as the onboard daemon applies it;
its steps take no policy decision.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from aquashield.core.contract import BRAKE_POWERS, LEG_BRAKE, LegBrake
from aquashield.runtime.control import SHIELD_LAYERS, Source
from aquashield.runtime.lookahead import LookaheadConfig

if TYPE_CHECKING:
    from aquashield.sim_fmu.scenario import Scenario

INTERVENTION_WINDOW_STEPS = 30
"""A collision within this many control steps (3 s) of a shield intervention is counted
as one that came soon after an intervention."""


def evaluate_policy(policy: str | Path, scenario: str | Path | Scenario = "test", episodes: int = 48, seed: int = 0,
                    shield: str | Path | None = None, progress: bool = False, repair: str = "nearest",
                    continuous_repair: str = "ahead", leg_brake: LegBrake | None = LEG_BRAKE,
                    lookahead: LookaheadConfig | None = None) -> dict:
    """Targets reached, collisions and time-outs over ``episodes`` episodes.

    The shield has two layers, as the daemon flies them (:mod:`aquashield.runtime.control`):
    with ``shield`` (the policy's index) every decision passes the runtime's
    :class:`~aquashield.runtime.guard.ShieldGuard` on the observation the policy sees (the
    simulator knows it exactly, so the uncertainty box is that point); with ``lookahead``
    (:class:`~aquashield.runtime.lookahead.LookaheadConfig`) the lookahead layer flies each
    command ahead from the boat's true state against the lidar echoes it remembers (forgotten
    when an episode starts from a new pose). With either, each episode is flown twice from
    the same snapshot of the simulation (boat, sea, target, sensor noise generator):
    unshielded, and shielded; the mission goes on from where the shielded run ended. The
    pairs say what the shield changed: ``shield_caused_collisions`` counts episodes whose
    shielded run collided while the unshielded one did not, ``shield_prevented_collisions``
    the reverse, ``prevented_by`` splits the prevented ones by the layers that acted in the
    shielded run, and ``unshielded_paired`` gives the unshielded outcomes from the same starts.
    ``interventions_by_layer`` counts the shield's replaced commands by layer (properties,
    lookahead, stop). ``repair`` is the guard's rule for a discrete policy's forbidden action
    (:data:`aquashield.runtime.guard.REPAIRS`), ``continuous_repair`` for a continuous
    policy's forbidden command (:data:`aquashield.runtime.guard.CONTINUOUS_REPAIRS`).
    ``leg_brake`` is the vehicle's brake before a sharp leg (None: none), recorded as
    ``leg_brake`` (its settings, or None); ``brake_steps`` counts its steps.
    ``progress`` shows a progress bar over the episodes."""
    from tqdm import tqdm

    from aquashield.core.index import load_index
    from aquashield.runtime.control import ControlStep
    from aquashield.runtime.guard import ShieldGuard
    from aquashield.runtime.lookahead import Lookahead
    from aquashield.runtime.policy import Policy

    pol = Policy(policy)
    guard = None
    if shield is not None:
        guard = ShieldGuard.for_policy(load_index(shield, pol.sha256), pol, repair, continuous_repair)
    look = None if lookahead is None or not lookahead.enabled else Lookahead(lookahead)
    shielding = guard is not None or look is not None
    env = policy_env(pol, scenario, leg_brake)
    free, shielded = ControlStep(pol), ControlStep(pol, guard, lookahead=look)  # the env flies the leg brake
    out: Counter = Counter()
    paired: Counter = Counter()
    prevented_by: Counter = Counter()
    try:
        obs, info = env.reset(seed=seed)
        label = f"evaluate {Path(policy).name} on {env.scenario.name}" + (" (shielded)" if shielding else "")
        for _ in tqdm(range(episodes), desc=label, unit="episode", disable=not progress):
            if look is not None and not info["kept_pose"]:
                look.clear()  # a new start (and, on a varied scenario, a new layout)
            if shielding:
                snap = env.task.get_state()
                alone, _ = fly_episode(env, free, obs, info["braking"], Counter())
                paired[alone] += 1
                env.task.set_state(snap)
            before = Counter(shielded.sources)
            outcome, since = fly_episode(env, shielded, obs, info["braking"], out)
            out[outcome] += 1
            if shielding:
                acted = {s.value for s, n in (shielded.sources - before).items() if n and s in SHIELD_LAYERS}
                out["shield_caused_collisions"] += outcome == "collisions" != alone
                prevented = alone == "collisions" != outcome
                out["shield_prevented_collisions"] += prevented
                if prevented:
                    prevented_by[" + ".join(sorted(acted)) or "none"] += 1
                if outcome == "collisions" and since is not None and since < INTERVENTION_WINDOW_STEPS:
                    out["collisions_after_intervention"] += 1
            obs, info = env.reset()  # after a success the boat keeps its pose and gets the next target
    finally:
        env.close()
    result = {"episodes": episodes, "reached": out["reached"], "collisions": out["collisions"],
              "timeouts": out["timeouts"], "success_rate": out["reached"] / episodes, "steps": out["steps"],
              "brake_steps": out["brake_steps"], "leg_brake": None if leg_brake is None else asdict(leg_brake)}
    if shielding:
        layers = {s.value: shielded.sources[s] for s in SHIELD_LAYERS}
        repair_rule = None if guard is None else guard.repair if pol.discrete else guard.continuous_repair
        result |= {"shield_repair": repair_rule,
                   "lookahead": None if look is None else asdict(look.config),
                   "interventions": sum(layers.values()), "interventions_by_layer": layers,
                   "decisions": sum(shielded.sources.values()) - shielded.sources[Source.BRAKE],
                   "collisions_after_intervention": out["collisions_after_intervention"],
                   "shield_caused_collisions": out["shield_caused_collisions"],
                   "shield_prevented_collisions": out["shield_prevented_collisions"],
                   "prevented_by": dict(prevented_by),
                   "unshielded_paired": {k: paired[k] for k in ("reached", "collisions", "timeouts")}}
    return result


def policy_env(pol, scenario, leg_brake: LegBrake | None):
    """The environment a :class:`~aquashield.runtime.policy.Policy` flies: its action space and its
    own action table, with the leg brake ``leg_brake``."""
    from aquashield.core.contract import ActionMode
    from aquashield.sim_fmu.env import AquaticNavEnv

    return AquaticNavEnv(scenario, action_mode=ActionMode.DISCRETE if pol.discrete else ActionMode.CONTINUOUS,
                         motor_table=pol.motor_table, leg_brake=leg_brake)


def fly_episode(env, step, obs: np.ndarray, braking: bool, out: Counter, on_step=None) -> tuple[str, int | None]:
    """Flies one episode from ``obs`` with the control step ``step``, counting its control steps in
    ``out["steps"]`` and those of them the leg brake took in ``out["brake_steps"]`` (the step counts
    its commands by source): (outcome, control steps from the last intervention to the end, or
    None). A step with a lookahead layer is given the boat's true state and lidar, timed by
    the simulation's clock. ``on_step(obs, motors, braking)``, when given, sees each step before it is
    taken."""
    from aquashield.runtime.lookahead import Vehicle

    step.policy.reset()  # the recurrent state starts afresh at every target
    since = None
    idle = 0 if step.policy.discrete else np.zeros(2, np.float32)  # the env ignores a braking step's action
    looking = step.lookahead is not None
    range_m = env.scenario.sensors.lidar_range_m
    while True:
        vehicle = Vehicle(env.task.fmu.time_s, env.vehicle_state(), env.lidar_m, range_m) if looking else None
        if braking:
            action, replaced, motors = idle, False, BRAKE_POWERS
            out["brake_steps"] += 1
            step.braked(vehicle)
        else:  # the exact observation: its uncertainty box is the point
            command = step.decide(obs, vehicle=vehicle, surge_mps=env.forward_speed_mps)
            action, replaced, motors = command.policy_command(), command.replaced, command.motors
        if on_step is not None:
            on_step(obs, motors, braking)
        since = 0 if replaced else (None if since is None else since + 1)
        if not braking and step.policy.discrete and command.action is None:  # the stop or an escape: no action gives it
            obs, _r, term, trunc, info = env.step_motors(motors)
        else:
            obs, _r, term, trunc, info = env.step(action)
        braking = info["braking"]
        out["steps"] += 1
        if term or trunc:
            outcome = "reached" if info.get("is_success") else "collisions" if term else "timeouts"
            return outcome, since
