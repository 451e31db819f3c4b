"""The population layer: Gaussian mutation, mean crossover and parallel tour evaluation.

Two ways to use a population on top of a gradient learner (Rainbow or PPO), every
``every`` episodes:

* **GDRL** (GRainbow, GPPO): ``children`` mutated copies of the agent's policy are
  evaluated beside it; the best child *replaces* the policy when it beats it.
* **Population-enhanced** (PER, PEPPO; the paper's method): the same children, but a
  winning child is blended in by mean crossover, theta <- tau theta + (1 - tau) theta_best
  with tau = 0.6.

Mutation perturbs each weight independently with probability ``mut_p`` (0.2) by
N(0, ``mut_v``^2) noise (0.15). Fitness is the number of targets of the evaluation
scenario's fixed tour that the greedy (deterministic) policy reaches; each individual
sails the tour on its own boat, and the individuals are spread over worker processes,
each running a vector environment with one boat per individual it holds. Evaluation
transitions come back to the trainer (Rainbow puts a share of them into its replay).
"""

from __future__ import annotations

from concurrent.futures import Executor
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from aquashield.core.backend import LOCAL, Backend
from aquashield.core.contract import ActionMode
from aquashield.sim_fmu.scenario import Scenario, TargetMode, load_scenario
from aquashield.training.nets import PolicyNet
from aquashield.training.options import Blend


@dataclass(frozen=True)
class PopulationConfig:
    every: int = 50
    """Episodes between population phases (G)."""
    children: int = 5
    """Mutated children per phase (N)."""
    mut_p: float = 0.2
    """Probability that a weight is mutated."""
    mut_v: float = 0.15
    """Standard deviation of the Gaussian mutation."""
    tau: float = 0.6
    """Share of the agent's weights kept by the crossover."""
    workers: int = 2
    """Evaluation worker processes."""
    replay_share: float = 0.25
    """Share of evaluation transitions that Rainbow adds to its replay (feed-forward only: the
    recurrent replay would need the state, which evaluation does not record)."""
    scenario: str | Scenario = "evaluation"
    """Scenario whose fixed target tour gives the fitness (name, TOML path or loaded)."""

    def __post_init__(self):
        for name, least in (("every", 1), ("children", 1), ("workers", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < least:
                raise ValueError(f"population {name} = {v!r} must be an integer of at least {least}")
        for name in ("mut_p", "tau", "replay_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:  # also refuses NaN
                raise ValueError(f"population {name} = {getattr(self, name)!r} must lie in [0, 1]")
        if not 0.0 <= self.mut_v < float("inf"):
            raise ValueError(f"population mut_v = {self.mut_v!r} must be a finite standard deviation of at least 0")


def mutate(params: dict[str, torch.Tensor], p: float, scale: float, rng: np.random.Generator
           ) -> dict[str, torch.Tensor]:
    """A copy of ``params`` where each entry is perturbed with probability ``p`` by N(0, scale^2)."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"mutation probability {p} must lie in [0, 1]")
    if scale < 0:
        raise ValueError(f"mutation scale {scale} must be >= 0")
    out = {}
    for k, v in params.items():
        mask = rng.random(tuple(v.shape)) < p
        noise = rng.normal(0.0, scale, tuple(v.shape)) * mask
        out[k] = v.detach().clone() + torch.as_tensor(noise, dtype=v.dtype)
    return out


def crossover(agent: dict[str, torch.Tensor], best: dict[str, torch.Tensor], tau: float) -> dict[str, torch.Tensor]:
    """Mean crossover: tau * agent + (1 - tau) * best, entry by entry."""
    if not 0.0 <= tau <= 1.0:
        raise ValueError(f"crossover tau {tau} must lie in [0, 1]")
    if agent.keys() != best.keys():
        raise ValueError("crossover of parameter sets with different entries")
    return {k: tau * agent[k].detach() + (1.0 - tau) * best[k].detach() for k in agent}


def policy_params(net: nn.Module) -> dict[str, torch.Tensor]:
    """The mutable parameters (weights and biases; not PPO's exploration log std)."""
    return {k: v.detach().clone() for k, v in net.named_parameters() if k != "log_std"}


def load_params(net: nn.Module, params: dict[str, torch.Tensor]) -> None:
    with torch.no_grad():
        for k, v in net.named_parameters():
            if k in params:
                v.copy_(params[k])


# ------------------------------------------------------------------ evaluation
@dataclass(frozen=True)
class Individual:
    params: dict[str, torch.Tensor]
    obs_mean: np.ndarray | None = None
    obs_std: np.ndarray | None = None
    """PPO's input normaliser (None: raw observations)."""


@dataclass
class TourResult:
    targets_reached: int
    collisions: int
    steps: int
    transitions: list | None = None
    """(obs, action, reward, next_obs, terminated, truncated) per step (discrete policies)."""


def _evaluate_group(args) -> list[TourResult]:
    """Worker: sails the tour with each individual on its own boat of one vector env."""
    factory, individuals, scenario, seed, keep_transitions = args
    torch.set_num_threads(1)
    from aquashield.sim_fmu.vector_env import AquaticNavVectorEnv

    sc = load_scenario(scenario)
    if sc.targets.mode is not TargetMode.SEQUENCE:
        raise ValueError(f"scenario {scenario!r} has no fixed target tour (targets.mode must be 'sequence')")
    tour = len(sc.targets.points)
    nets = []
    for ind in individuals:
        net = factory()
        load_params(net, ind.params)
        net.eval()
        nets.append(net)
    k = len(individuals)
    mode = ActionMode.CONTINUOUS if isinstance(nets[0], PolicyNet) else ActionMode.DISCRETE
    env = AquaticNavVectorEnv(k, sc, mode)
    results = [TourResult(0, 0, 0, [] if keep_transitions else None) for _ in range(k)]
    episodes = np.zeros(k, np.int64)
    try:
        obs, _ = env.reset(seed=[seed] * k)
        states = [None] * k
        ignore = np.zeros(k, bool)  # this step is an autoreset: its action is not used
        fresh = np.zeros(k, bool)  # this observation starts an episode: zero the state first
        while (episodes < tour).any():
            acts = []
            with torch.no_grad():
                for i, (net, ind) in enumerate(zip(nets, individuals, strict=True)):
                    x = obs[i:i + 1]
                    if ind.obs_mean is not None:
                        x = ((x - ind.obs_mean) / ind.obs_std).astype(np.float32)
                    if fresh[i]:
                        states[i] = None
                    y, states[i] = net(torch.as_tensor(x), states[i])
                    acts.append(y[0].numpy() if mode is ActionMode.CONTINUOUS else int(y[0].argmax()))
            actions = np.asarray(acts) if mode is ActionMode.CONTINUOUS else np.asarray(acts, np.int64)
            if mode is ActionMode.CONTINUOUS:
                actions = np.clip(actions, *nets[0].motor_range)
            nobs, rew, term, trunc, info = env.step(actions)
            for i in range(k):
                if ignore[i] or episodes[i] >= tour:
                    continue
                r = results[i]
                r.steps += 1
                if r.transitions is not None:
                    r.transitions.append((obs[i].copy(), int(actions[i]), float(rew[i]), nobs[i].copy(),
                                          bool(term[i]), bool(trunc[i])))
                if term[i] or trunc[i]:
                    episodes[i] += 1
                    r.targets_reached += int(info["is_success"][i])
                    r.collisions += int(info["collision"][i])
            fresh, ignore = ignore, term | trunc
            obs = nobs
    finally:
        env.close()
    return results


class Evaluator:
    """A pool of evaluation workers, kept for the whole training run.

    Locally the individuals are spread over ``cfg.workers`` forked processes, each sailing
    its share on the boats of one vector environment; on Ray each individual is one task.
    The boats are independent and sail the same seeded tour, so the grouping does not
    change any result.
    """

    def __init__(self, factory, cfg: PopulationConfig, backend: Backend = LOCAL):
        self.factory, self.cfg, self.backend = factory, cfg, backend
        self.pool: Executor | None = (backend.executor(cfg.workers, fork=True)
                                      if cfg.workers > 1 or backend.is_ray else None)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None

    def __enter__(self) -> Evaluator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def evaluate(self, individuals: list[Individual], seed: int, keep_transitions: bool = False
                 ) -> list[TourResult]:
        n_groups = len(individuals) if self.backend.is_ray else max(1, min(self.cfg.workers, len(individuals)))
        groups = np.array_split(np.arange(len(individuals)), n_groups)
        tasks = [(self.factory, [individuals[i] for i in g], self.cfg.scenario, seed, keep_transitions)
                 for g in groups if len(g)]
        outs = list(self.pool.map(_evaluate_group, tasks) if self.pool is not None else map(_evaluate_group, tasks))
        return [r for group in outs for r in group]


@dataclass(frozen=True)
class PhaseReport:
    fitness: list[int]
    """Targets reached: the agent first, then each child."""
    winner: int | None
    """Index of the child that beat the agent (None: the agent stays)."""


def population_phase(net: nn.Module, evaluator: Evaluator, cfg: PopulationConfig, blend: Blend,
                     rng: np.random.Generator, seed: int, obs_norm: tuple[np.ndarray, np.ndarray] | None = None,
                     keep_transitions: bool = False) -> tuple[PhaseReport, list[TourResult]]:
    """One phase: mutate, evaluate agent and children in parallel, blend a winner into ``net``."""
    base = policy_params(net)
    children = [mutate(base, cfg.mut_p, cfg.mut_v, rng) for _ in range(cfg.children)]
    mean, std = obs_norm if obs_norm is not None else (None, None)
    inds = [Individual(p, mean, std) for p in (base, *children)]
    results = evaluator.evaluate(inds, seed, keep_transitions)
    fitness = [r.targets_reached for r in results]
    best = int(np.argmax(fitness[1:]))
    winner = best if fitness[1 + best] > fitness[0] else None
    if winner is not None:
        chosen = children[winner]
        load_params(net, chosen if blend is Blend.REPLACE else crossover(base, chosen, cfg.tau))
    return PhaseReport(fitness, winner), results
