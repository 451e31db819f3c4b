"""Simulation throughput benchmark (``aquashield bench sim``).

Measures boat-steps per second (one boat advanced by one 0.1 s control step), with
waves and lidar on, for:

  (a) the C-only harness stepping the same model through its FMI functions,
  (b) the Python fast path with one boat,
  (c) the Python fast path with N boats in one FMU instance,
  (d) the vector environment with N boats, including observation, reward and autoreset,

and the ratio (d)/(a). The four run in one process tree in interleaved rounds; the
figures are medians over rounds and the ratio is the median of the per-round ratios, so
that noise from other load on the machine hits all configurations alike.
"""

from __future__ import annotations

import statistics
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aquashield.sim_fmu import build
from aquashield.sim_fmu.fmu import BatchFmu, ResetRequest
from aquashield.sim_fmu.layout import GLOBAL_INTS, Layout
from aquashield.sim_fmu.nav import TASK_FIELDS
from aquashield.sim_fmu.scenario import Scenario, load_scenario


@dataclass(frozen=True)
class BenchResult:
    """Medians over interleaved rounds; ``ratio`` is the median of the per-round ratios."""

    n_boats: int
    rounds: int
    c_harness: float
    python_n1: float
    python_n: float
    vector_env: float
    ratio: float

    def table(self) -> str:
        n = self.n_boats
        rows = [
            (f"(a) C harness, N={n}", self.c_harness),
            ("(b) Python fast path, N=1", self.python_n1),
            (f"(c) Python fast path, N={n}", self.python_n),
            (f"(d) vector env, N={n} (obs + reward)", self.vector_env),
        ]
        lines = [f"{'configuration':<40}{'boat-steps/s':>14}   (median of {self.rounds} interleaved rounds)"]
        lines += [f"{name:<40}{value:>14,.0f}" for name, value in rows]
        lines.append(f"{'ratio (d)/(a)':<40}{self.ratio:>14.2f}")
        return "\n".join(lines)


def _timed(fn, n_boats: int, seconds: float) -> float:
    """Runs ``fn(steps)`` with growing step counts until it lasts ``seconds``; boat-steps/s."""
    steps = 50
    while True:
        t0 = time.perf_counter()
        fn(steps)
        dt = time.perf_counter() - t0
        if dt >= seconds or steps > 10_000_000:
            return steps * n_boats / dt
        steps = int(steps * min(10.0, max(2.0, 1.2 * seconds / max(dt, 1e-6))))


def c_harness(scenario: Scenario, n_boats: int, seconds: float) -> float:
    gen = build.generate(n_boats)
    lay = Layout(n_boats)
    vrs = lay.vr_of()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        exe = Path(tmp) / "aq_harness"
        build.compile_harness(gen, exe)
        params = Path(tmp) / "params.txt"
        lines = []
        ints = {v.name for v in GLOBAL_INTS}
        for name, value in scenario.fmu_parameters().items():
            lines.append(f"{'i' if name in ints else 'r'} {vrs[name]} {value!r}")
        for k in range(n_boats):
            n, e = scenario.sample_free_point(rng, scenario.start.clearance_m)
            lines.append(f"r {lay.boat_real_vr(k, 'resetNorth')} {n!r}")
            lines.append(f"r {lay.boat_real_vr(k, 'resetEast')} {e!r}")
            lines.append(f"p {n!r} {e!r}")
        params.write_text("\n".join(lines) + "\n")
        fields = Path(tmp) / "fields.txt"
        fields.write_text("\n".join(str(lay.boat_real_vr(k, f)) for k in range(n_boats) for f in TASK_FIELDS))
        steps = 100
        while True:
            out = subprocess.run([str(exe), str(params), str(steps), str(fields)], capture_output=True,
                                 text=True, check=True).stdout
            rate = float(out.split()[1])
            if steps * n_boats / rate >= seconds:
                return rate
            steps = int(steps * max(2.0, 1.2 * seconds * rate / (steps * n_boats)))


def python_fast_path(scenario: Scenario, n_boats: int, seconds: float) -> float:
    """Steps the FMU with random motor commands; collided boats restart (as in the harness)."""
    rng = np.random.default_rng(0)
    starts = [scenario.sample_free_point(rng, scenario.start.clearance_m) for _ in range(64)]
    with BatchFmu(build.cached_fmu(n_boats), scenario.fmu_parameters(), TASK_FIELDS) as fmu:
        fmu.request_resets([ResetRequest(k, *starts[k % 64], 0.0, k) for k in range(n_boats)])
        actions = rng.uniform(0.4, 1.0, (256, n_boats, 2))
        clearance = fmu.outputs[:, fmu.out_index["clearance"]]
        count = [0]

        def run(steps: int) -> None:
            for i in range(steps):
                fmu.inputs[:] = actions[i & 255]
                fmu.step()
                hit = np.flatnonzero(clearance <= 0.0)
                if hit.size:
                    fmu.request_resets([ResetRequest(int(k), *starts[(count[0] + j) % 64], 0.0, int(k))
                                        for j, k in enumerate(hit)])
                    count[0] += hit.size

        return _timed(run, n_boats, seconds)


def vector_env(scenario: Scenario, n_boats: int, seconds: float) -> float:
    from aquashield.sim_fmu.vector_env import AquaticNavVectorEnv

    env = AquaticNavVectorEnv(n_boats, scenario)
    try:
        env.reset(seed=0)
        # Mostly forward actions with random steering, drawn before timing.
        actions = np.random.default_rng(0).choice(7, size=(256, n_boats), p=[.1, .1, .15, .3, .15, .1, .1])

        def run(steps: int) -> None:
            for i in range(steps):
                env.step(actions[i & 255])

        return _timed(run, n_boats, seconds)
    finally:
        env.close()


def run_bench(n_boats: int = 64, seconds: float = 2.0, scenario: str | Scenario = "training",
              rounds: int = 3) -> BenchResult:
    """Runs (a)-(d) ``rounds`` times, interleaved, so that machine noise hits all of them alike."""
    if rounds < 1:
        raise ValueError(f"rounds={rounds} must be at least 1")
    sc = load_scenario(scenario)
    a, b, c, d = [], [], [], []
    for _ in range(rounds):
        a.append(c_harness(sc, n_boats, seconds))
        b.append(python_fast_path(sc, 1, seconds))
        c.append(python_fast_path(sc, n_boats, seconds))
        d.append(vector_env(sc, n_boats, seconds))
    med = statistics.median
    return BenchResult(n_boats, rounds, med(a), med(b), med(c), med(d), med(x / y for x, y in zip(d, a, strict=True)))
