"""How every candidate model of some training runs does on one scenario, run by run.

`aquashield ship` picks one model per action space; this shows the spread it picks from:
each run's ``policy.onnx`` and best-k models (``best/*.onnx``), flown unshielded as
`aquashield evaluate` flies them, with the mean and range per group of runs. Groups are
given as ``LABEL=RUN[,RUN...]``, for example runs trained on two scenarios:

    python experiments/candidates.py fixed=runs/per_s0,runs/per_s1 varied=runs/dr_s0,runs/dr_s1 \\
        [--scenario test] [--episodes 300]

With ``--ensemble K`` each group is instead one ensemble of the first K candidates of each of
its runs (``policy.onnx`` first, then the best-k models by episode), as ``aquashield ship
--candidates ensemble`` builds it from all of them, flown from every seed of ``--seeds``.
"""

from __future__ import annotations

import argparse
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from aquashield.cli import seed_list
from aquashield.sim_fmu.evaluate import evaluate_policy
from aquashield.training.ship import candidate_models


def _run(args: tuple[str, str, int, int]) -> tuple[tuple[str, int], dict]:
    model, scenario, episodes, seed = args
    return (model, seed), evaluate_policy(model, scenario, episodes, seed)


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
    ap.add_argument("--ensemble", type=int, metavar="K",
                    help="evaluate one ensemble per group, of the first K candidates of each run")
    ap.add_argument("--seeds", type=seed_list, default="0", help="comma-separated evaluation seeds (default: 0)")
    a = ap.parse_args()
    seeds, listed = a.seeds, ",".join(map(str, a.seeds))
    if a.ensemble is not None:
        if a.ensemble < 1:
            ap.error(f"--ensemble {a.ensemble}: give the number of candidates per run, at least 1")
        _ensembles(a, seeds, listed)
        return
    jobs = [(str(m), a.scenario, a.episodes, s) for _, runs in a.groups for r in runs for m in candidate_models(r)
            for s in seeds]
    with ProcessPoolExecutor(a.workers) as pool:
        reached: dict[str, int] = {}  # targets per model over all seeds
        for (m, _), r in pool.map(_run, jobs):
            reached[m] = reached.get(m, 0) + r["reached"]
    print(f"Targets reached on {a.scenario!r} over {a.episodes} episodes (seeds {listed}), unshielded.\n")
    print("| group | run | models | per model | mean |")
    print("|---|---|---:|---|---:|")
    for label, runs in a.groups:
        every = []
        for r in runs:
            rates = [100 * reached[str(m)] / (a.episodes * len(seeds)) for m in candidate_models(r)]
            every += rates
            print(f"| {label} | {r.name} | {len(rates)} | {', '.join(f'{x:.1f}' for x in rates)} | "
                  f"{np.mean(rates):.1f} % |")
        print(f"| **{label}** | all | {len(every)} | {min(every):.1f} - {max(every):.1f} | "
              f"**{np.mean(every):.1f} %** |")


def _ensembles(a: argparse.Namespace, seeds: tuple[int, ...], listed: str) -> None:
    import onnx

    from aquashield.training.ensemble import average_models

    with tempfile.TemporaryDirectory() as tmp:
        models, sizes = {}, {}
        for label, runs in a.groups:
            members = [m for r in runs for m in candidate_models(r)[:a.ensemble]]
            if len(members) < 2:
                raise SystemExit(f"group {label}: {len(members)} member; an ensemble needs at least 2")
            models[label] = str(Path(tmp) / f"ensemble_{len(models)}.onnx")
            onnx.save(average_models(members), models[label])
            sizes[label] = len(members)
        jobs = [(models[label], a.scenario, a.episodes, s) for label, _ in a.groups for s in seeds]
        with ProcessPoolExecutor(a.workers) as pool:
            results = dict(pool.map(_run, jobs))
    print(f"Targets reached on {a.scenario!r} over {a.episodes} episodes per seed, unshielded, by ensembles of "
          f"the first {a.ensemble} candidates of each run.\n")
    print(f"| group | members | per seed ({listed}) | all |")
    print("|---|---:|---|---:|")
    for label, _ in a.groups:
        per = [results[(models[label], s)]["reached"] for s in seeds]
        print(f"| {label} | {sizes[label]} | {' / '.join(map(str, per))} | "
              f"{100 * sum(per) / (a.episodes * len(seeds)):.1f} % |")


if __name__ == "__main__":
    main()
