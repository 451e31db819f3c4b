"""Prints the cost of one recurrent Rainbow gradient step with the stored state only and
with windowed replay (``RainbowConfig.history``), measured in one process, one torch thread.

    python experiments/rainbow_update.py [--history 10] [--updates 300]

The replay is filled with real transitions: eight agents' boats sailing the training
scenario under random actions. Reported: milliseconds per gradient step for each setting
(median of five rounds) and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from aquashield.sim_fmu.vector_env import AquaticNavVectorEnv
from aquashield.training.nets import Arch
from aquashield.training.rainbow import Rainbow, RainbowConfig


def fill(agent: Rainbow, env: AquaticNavVectorEnv, steps: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    fresh, ignore = np.ones(env.num_envs, bool), np.zeros(env.num_envs, bool)
    for _ in range(steps):
        agent.begin_episodes(fresh)
        agent.act(obs)
        actions = rng.integers(0, 7, env.num_envs)
        nobs, rew, term, trunc, _ = env.step(actions)
        agent.observe(obs, actions, rew, nobs, term, trunc, ignore)
        fresh, ignore, obs = ignore, term | trunc, nobs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--history", type=int, default=10, help="window of the windowed setting (default: 10)")
    ap.add_argument("--updates", type=int, default=300, help="gradient steps per round (default: 300)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    env = AquaticNavVectorEnv(8, "training")
    agents = {}
    try:
        for h in (0, args.history):
            # learning_starts above the fill: no gradient step while filling
            agents[h] = Rainbow(Arch.LSTM, 8, RainbowConfig(history=h, learning_starts=10**9))
            fill(agents[h], env, 600)
    finally:
        env.close()
    ms = {h: [] for h in agents}
    for _ in range(5):
        for h, agent in agents.items():
            t0 = time.perf_counter()
            for _ in range(args.updates):
                agent.update()
            ms[h].append((time.perf_counter() - t0) / args.updates * 1e3)
    base, win = statistics.median(ms[0]), statistics.median(ms[args.history])
    print(f"transitions in each replay: {len(agents[0].replay)}")
    print(f"stored state only:        {base:.2f} ms per gradient step (batch {agents[0].cfg.batch})")
    print(f"history {args.history:2d} (window {agents[args.history].replay.window}): {win:.2f} ms per gradient step")
    print(f"ratio: {win / base:.2f}")


if __name__ == "__main__":
    main()
