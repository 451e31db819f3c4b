"""How every candidate model of some training runs does on one scenario, run by run.

`aquashield ship` picks one model per action space; this shows the spread it picks from:
each run's ``policy.onnx`` and best-k models (``best/*.onnx``), flown unshielded as
`aquashield evaluate` flies them, with the mean and range per group of runs. Groups are
given as ``LABEL=RUN[,RUN...]``, for example runs trained on two scenarios:

    python bench/candidates.py fixed=runs/per_s0,runs/per_s1 varied=runs/dr_s0,runs/dr_s1 \\
        [--scenario test] [--episodes 300]
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from aquashield.evaluate import evaluate_policy
from training.ship import candidate_models


def _run(args: tuple[str, str, int]) -> tuple[str, dict]:
    model, scenario, episodes = args
    return model, evaluate_policy(model, scenario, episodes, 0)


def parse_group(text: str) -> tuple[str, list[Path]]:
    label, sep, runs = text.partition("=")
    if not sep or not runs:
        raise argparse.ArgumentTypeError(f"group {text!r} must read LABEL=RUN[,RUN...]")
    paths = [Path(r) for r in runs.split(",")]
    missing = [str(p) for p in paths if not (p / "policy.onnx").is_file()]
    if missing:
        raise argparse.ArgumentTypeError(f"no policy.onnx in {', '.join(missing)}; give training run folders")
    return label, paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("groups", nargs="+", type=parse_group, metavar="LABEL=RUN[,RUN...]")
    ap.add_argument("--scenario", default="test")
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    jobs = [(str(m), a.scenario, a.episodes) for _, runs in a.groups for r in runs for m in candidate_models(r)]
    with ProcessPoolExecutor(a.workers) as pool:
        results = dict(pool.map(_run, jobs))
    print(f"Targets reached on {a.scenario!r} over {a.episodes} episodes (seed 0), unshielded.\n")
    print("| group | run | models | per model | mean |")
    print("|---|---|---:|---|---:|")
    for label, runs in a.groups:
        every = []
        for r in runs:
            rates = [100 * results[str(m)]["success_rate"] for m in candidate_models(r)]
            every += rates
            print(f"| {label} | {r.name} | {len(rates)} | {', '.join(f'{x:.1f}' for x in rates)} | "
                  f"{np.mean(rates):.1f} % |")
        print(f"| **{label}** | all | {len(every)} | {min(every):.1f} - {max(every):.1f} | "
              f"**{np.mean(every):.1f} %** |")


if __name__ == "__main__":
    main()
