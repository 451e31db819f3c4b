"""Where the shipped policies lose targets between the training and the unseen test scenario.

The test scenario differs from the training one in three things: its obstacle layout, a
rougher sea and a 0.2 m/s cross current. This flies each policy (unshielded, as
`aquashield evaluate`) on the two scenarios and on hybrids that change one thing at a time,
and prints the share of targets reached:

    python experiments/scenario_gap.py [--episodes 300] [--seeds 0,1,2] [--policies policies/discrete.onnx ...]

With several seeds each cell sums their episodes (``--episodes`` per seed).
"""

from __future__ import annotations

import argparse
import dataclasses
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from aquashield.cli import seed_list
from aquashield.sim_fmu.evaluate import evaluate_policy
from aquashield.sim_fmu.scenario import Current, Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[1]


def variants() -> dict[str, Scenario]:
    train, test = load_scenario("training"), load_scenario("test")
    calm = dataclasses.replace(test, name="test-layout", sea=train.sea, current=Current())
    return {
        "training": train,
        "training layout, test sea and current": dataclasses.replace(train, name="training-rough", sea=test.sea,
                                                                    current=test.current),
        "test layout, training sea, no current": calm,
        "test, no current": dataclasses.replace(test, name="test-no-current", current=Current()),
        "test": test,
    }


def _run(args: tuple[str, str, Scenario, int, int]) -> tuple[str, str, dict]:
    policy, label, scenario, episodes, seed = args
    return policy, label, evaluate_policy(policy, scenario, episodes, seed)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--policies", nargs="+", default=[str(ROOT / "policies" / f"{n}.onnx")
                                                      for n in ("discrete", "continuous")])
    ap.add_argument("--seeds", type=seed_list, default="0", help="comma-separated evaluation seeds (default: 0)")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    jobs = [(p, label, sc, a.episodes, seed)
            for p in a.policies for label, sc in variants().items() for seed in a.seeds]
    with ProcessPoolExecutor(a.workers) as pool:
        results = list(pool.map(_run, jobs))
    names = [Path(p).stem for p in a.policies]
    seeds = ", ".join(map(str, a.seeds))
    print(f"Targets reached over {a.episodes * len(a.seeds)} episodes (seeds {seeds}), unshielded; collisions / "
          "time-outs in brackets.\n")
    print("| scenario | " + " | ".join(names) + " |")
    print("|---|" + "---:|" * len(names))
    for label in variants():
        cells = []
        for p in a.policies:
            rs = [r for q, lab, r in results if q == p and lab == label]
            reached, n = sum(r["reached"] for r in rs), sum(r["episodes"] for r in rs)
            collisions, timeouts = sum(r["collisions"] for r in rs), sum(r["timeouts"] for r in rs)
            cells.append(f"{100 * reached / n:.1f} % ({collisions} / {timeouts})")
        print(f"| {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
