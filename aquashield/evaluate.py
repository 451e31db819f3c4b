"""Success rate of an ONNX policy on a scenario, as the shipped policies' provenance records it.

The policy (through the runtime's :class:`~runtime.policy.Policy`, the code that flies it) drives
:class:`~sim_fmu.env.AquaticNavEnv` for ``episodes`` episodes from ``seed``; an episode ends at
its target, at a collision or at the time limit, and ``reset()`` then starts the next one
(after a success the boat keeps its pose and speed and gets a new target, the paper's
protocol; after a failure it starts afresh). The recurrent state is zeroed
at every new target. A discrete policy's actions map to motor powers through the table in
its own metadata, as the runtime flies them.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np


def evaluate_policy(policy: str | Path, scenario: str = "test", episodes: int = 48, seed: int = 0) -> dict:
    from runtime.policy import Policy
    from sim_fmu.contract import ActionMode
    from sim_fmu.env import AquaticNavEnv

    pol = Policy(policy)
    env = AquaticNavEnv(scenario, action_mode=ActionMode.DISCRETE if pol.discrete else ActionMode.CONTINUOUS,
                        motor_table=pol.motor_table)
    try:
        obs, _ = env.reset(seed=seed)
        pol.reset()
        out: Counter = Counter()
        while sum(out.values()) < episodes:
            d = pol.decide(obs)
            obs, _r, term, trunc, info = env.step(d.action if pol.discrete else d.motors.astype(np.float32))
            if term or trunc:
                ok = bool(info.get("is_success"))
                out["reached" if ok else ("collisions" if term else "timeouts")] += 1
                pol.reset()
                obs, _ = env.reset()  # after a success the boat keeps its pose and gets the next target
    finally:
        env.close()
    return {"episodes": episodes, "reached": out["reached"], "collisions": out["collisions"],
            "timeouts": out["timeouts"], "success_rate": out["reached"] / episodes}
