"""A continuous policy flown with PPO's kind of exploration noise, against the same policy greedy.

PPO trains and is scored (the training success rate) with time-correlated Gaussian noise on
its motor commands: e_t = beta e_(t-1) + sqrt(1 - beta^2) xi_t, each e_t standard normal, fresh
at every episode start, the command mean + sigma e_t clipped to the motor range
(``aquashield.training.ppo``). This flies any continuous ONNX policy that way, unshielded and without the
leg brake, as PPO's training episodes fly, so that a policy PPO did not train (a distilled
student) can be scored under PPO's noise. With sigma 0 it flies as ``aquashield evaluate
--scenario training --no-leg-brake`` does (the same outcomes):

    python experiments/noisy_flight.py policies/continuous.onnx --sigma 0 0.47 --episodes 200

sigma is in units of motor power (PPO's learned log_std of about -1.45 at episode 2000 is
2 exp(-1.45) = 0.47 over the range [-1, 1]). Each sigma flies the same episodes (one
environment seed) with its own noise stream.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np
from tqdm import tqdm

from aquashield.core.contract import ActionMode
from aquashield.runtime.policy import Policy, PolicyError
from aquashield.sim_fmu.env import AquaticNavEnv


def fly(policy: Policy, scenario: str, episodes: int, sigma: float, beta: float, seed: int) -> Counter:
    """Outcome counts ("reached", "collisions", "timeouts") over ``episodes`` noisy episodes."""
    low, high = policy.motor_range
    env = AquaticNavEnv(scenario, action_mode=ActionMode.CONTINUOUS, leg_brake=None)
    rng = np.random.default_rng(seed)
    out: Counter = Counter()
    try:
        obs, _ = env.reset(seed=seed)
        for _ in tqdm(range(episodes), desc=f"sigma {sigma:g}", unit="episode", leave=False):
            policy.reset()
            e = rng.standard_normal(2)
            while True:
                command = np.clip(policy.decide(obs).motors + sigma * e, low, high).astype(np.float32)
                obs, _, term, trunc, info = env.step(command)
                e = beta * e + np.sqrt(1.0 - beta * beta) * rng.standard_normal(2)
                if term or trunc:
                    out["reached" if info.get("is_success") else "collisions" if term else "timeouts"] += 1
                    break
            obs, _ = env.reset()
    finally:
        env.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("policy", help="a continuous policy ONNX (output motors)")
    ap.add_argument("--sigma", type=float, nargs="+", default=[0.0, 0.47],
                    help="noise standard deviations in motor-power units (default: 0 0.47)")
    ap.add_argument("--beta", type=float, default=0.9, help="the noise's step-to-step correlation (default 0.9)")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--scenario", default="training")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    if not 0.0 <= a.beta < 1.0:
        ap.error(f"--beta {a.beta}: give a correlation in [0, 1)")
    if any(not s >= 0.0 for s in a.sigma):
        ap.error(f"--sigma {a.sigma}: standard deviations must be at least 0")
    if a.episodes < 1:
        ap.error(f"--episodes {a.episodes}: give at least 1")
    try:
        policy = Policy(a.policy)
    except PolicyError as e:
        ap.error(str(e))
    if policy.discrete:
        ap.error(f"{a.policy} is a discrete policy (output q); this flies continuous ones (output motors)")
    print(f"{a.policy} on {a.scenario}, {a.episodes} episodes, beta {a.beta:g}")
    for sigma in a.sigma:
        out = fly(policy, a.scenario, a.episodes, sigma, a.beta, a.seed)
        print(f"  sigma {sigma:<5g} reached {out['reached'] / a.episodes:6.1%}  "
              f"collisions {out['collisions']:3d}  time-outs {out['timeouts']:3d}")


if __name__ == "__main__":
    main()
