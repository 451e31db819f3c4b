"""The SITL-free simulation demo: one tour of a scenario driven by the baseline planner.

Writes ``trajectory.png`` and ``summary.json`` into the output folder and returns the
summary. It stands in for ``aquashield demo`` until the SITL and runtime issues land.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from aquashield.files import write_atomic
from sim_fmu.baseline import DwaController
from sim_fmu.contract import ActionMode
from sim_fmu.env import AquaticNavEnv
from sim_fmu.plot import plot_trajectories
from sim_fmu.scenario import TargetMode, load_scenario


@dataclass(frozen=True)
class DemoSummary:
    scenario: str
    episodes: int
    targets_reached: int
    collisions: int
    timeouts: int
    mean_time_to_target_s: float | None
    simulated_s: float
    wall_clock_s: float
    trajectory_png: str

    def text(self) -> str:
        mean = f"{self.mean_time_to_target_s:.1f} s" if self.mean_time_to_target_s is not None else "n/a"
        return (f"scenario {self.scenario}: {self.targets_reached}/{self.episodes} targets reached, "
                f"{self.collisions} collisions, {self.timeouts} time-outs; mean time to target {mean}; "
                f"{self.simulated_s:.0f} s simulated in {self.wall_clock_s:.1f} s wall-clock\n"
                f"trajectory plot: {self.trajectory_png}")


def run_demo(out_dir: str | Path = "demo_output", scenario: str = "evaluation", episodes: int | None = None,
             seed: int = 0, progress: bool = True) -> DemoSummary:
    sc = load_scenario(scenario)
    sc.require_fixed_layout("the tour (one arena plot for every episode)")
    if episodes is None:
        episodes = len(sc.targets.points) if sc.targets.mode is TargetMode.SEQUENCE else 10
    if episodes < 1:
        raise ValueError(f"episodes={episodes} must be at least 1")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env = AquaticNavEnv(sc, ActionMode.DISCRETE)
    controller = DwaController(sc.sensors.lidar_range_m, sc.distance_normaliser_m)
    trajectories, targets, outcomes, times = [], [], [], []
    t0 = time.perf_counter()
    steps = 0
    try:
        obs, _ = env.reset(seed=seed)
        for _ in tqdm(range(episodes), desc="demo episodes", disable=not progress):
            path = [env.position_m]
            targets.append(env.target_m)
            while True:
                obs, _, terminated, truncated, info = env.step(controller(obs))
                steps += 1
                path.append(env.position_m)
                if terminated or truncated:
                    break
            outcome = "success" if info["is_success"] else "collision" if info["collision"] else "timeout"
            outcomes.append(outcome)
            if outcome == "success":
                times.append((len(path) - 1) * 0.1)
            trajectories.append(np.asarray(path))
            obs, _ = env.reset()
    finally:
        env.close()
    wall = time.perf_counter() - t0
    png = plot_trajectories(out / "trajectory.png", sc, trajectories, targets, outcomes,
                            f"scenario {sc.name!r}, dynamic-window baseline, seed {seed}")
    summary = DemoSummary(
        scenario=sc.name, episodes=episodes, targets_reached=outcomes.count("success"),
        collisions=outcomes.count("collision"), timeouts=outcomes.count("timeout"),
        mean_time_to_target_s=float(np.mean(times)) if times else None, simulated_s=steps * 0.1,
        wall_clock_s=wall, trajectory_png=str(png))
    write_atomic(out / "summary.json", json.dumps(asdict(summary), indent=2))
    return summary
