"""``aquashield ship``: makes one of several training runs the policy the product ships.

Each candidate run (an ``aquashield train`` output folder with its ``policy.onnx``, shield
index and verification report) flies the evaluation scenario's fixed targets through the
runtime's policy code; the run that reaches the most is chosen (ties: the higher training
success rate), as the paper selects a policy on hand-designed targets rather than on the
training curve. The chosen policy then sails the unseen test scenario, and its model, index,
report and a provenance file (the training command, commit, seed, budget, wall-clock, the
selection and the test result) are written into the policy folder as ``NAME.onnx``,
``NAME.shield``, ``NAME_report/`` and ``NAME.provenance.json``; every file is staged first
and moved into place only when all of them are ready.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

NAMES = ("discrete", "continuous")
"""Shipped policy names: a value-based run fills ``discrete``, a policy-gradient run ``continuous``."""


class ShipError(ValueError):
    """A candidate run or the destination cannot be used; the message names the fix."""


@dataclass(frozen=True)
class ShipConfig:
    runs: list[Path]
    name: str
    """``discrete`` or ``continuous``: the file names in ``dest``."""
    dest: Path = Path("policies")
    eval_episodes: int = 36
    """Episodes on the evaluation scenario per candidate (3 tours of its 12 targets)."""
    test_episodes: int = 48
    seed: int = 0
    run_by: str | None = None
    """The command that trained the runs (a benchmark), recorded beside each run's own."""


def _candidate(run: Path, name: str) -> dict:
    from training.train import Algo  # torch: only when shipping, not for the CLI's parser

    need = [run / "summary.json", run / "policy.onnx", run / "policy.shield", run / "report" / "report.md"]
    missing = [str(p) for p in need if not p.exists()]
    if missing:
        raise ShipError(f"run {run} is not a finished, verified training run (missing {', '.join(missing)}); "
                        "train it to the end without --no-verify first")
    try:
        summary = json.loads((run / "summary.json").read_text())
        algo = summary["algo"]
    except (ValueError, KeyError) as e:
        raise ShipError(f"{run / 'summary.json'} is unreadable ({e}); rerun the training with --resume") from None
    discrete = name == "discrete"
    if Algo(algo).value_based != discrete:
        fits = [a.value for a in Algo if a.value_based == discrete]
        raise ShipError(f"run {run} trained {algo!r}, which does not make a {name} policy "
                        f"(use a run of {', '.join(fits)})")
    return summary


def train_command(run: Path, summary: dict) -> str:
    """The ``aquashield train`` command that produced ``run`` (its settings that change the result)."""
    return (f"aquashield train --algo {summary['algo']} --arch {summary['arch']} --seed {summary['seed']} "
            f"--episodes {summary['episodes']} --out {run}")


def ship(cfg: ShipConfig, log=print) -> dict:
    """Selects, tests and installs the policy; returns its provenance."""
    from aquashield.evaluate import evaluate_policy
    from runtime.policy import Policy

    if cfg.name not in NAMES:
        raise ShipError(f"policy name {cfg.name!r} is not one of {', '.join(NAMES)}")
    if not cfg.runs:
        raise ShipError("no candidate runs given")
    summaries = [_candidate(r, cfg.name) for r in cfg.runs]
    scored = []
    for run, summary in zip(cfg.runs, summaries, strict=True):
        pol = Policy(run / "policy.onnx")
        if pol.discrete != (cfg.name == "discrete"):
            raise ShipError(f"{run / 'policy.onnx'} is not a {cfg.name} policy")
        training_rate = float(pol.metadata.get("aquashield.success_rate", summary["final_success_rate"]))
        ev = evaluate_policy(run / "policy.onnx", "evaluation", cfg.eval_episodes, cfg.seed)
        log(f"{run}: {ev['reached']}/{cfg.eval_episodes} evaluation targets, training success {training_rate:.2f}")
        scored.append((ev["reached"], training_rate, run, summary))
    reached, training_rate, run, summary = max(scored, key=lambda s: (s[0], s[1]))
    test = evaluate_policy(run / "policy.onnx", "test", cfg.test_episodes, cfg.seed)
    log(f"chosen {run}: {test['reached']}/{cfg.test_episodes} test targets")
    sha = hashlib.sha256((run / "policy.onnx").read_bytes()).hexdigest()
    prov = {
        "command": train_command(run, summary),
        **({"run_by": cfg.run_by} if cfg.run_by else {}),
        "commit": summary["commit"],
        "algorithm": summary["algo"],
        "architecture": summary["arch"],
        "seed": summary["seed"],
        "episodes": summary["episodes"],
        "steps": summary["steps"],
        "wall_clock_s": round(summary["wall_s"], 1),
        "training_success_rate": training_rate,
        "selected_as": (f"policy.onnx of the run (its best-k model with the highest training success rate); run "
                        f"chosen among {len(cfg.runs)} by targets reached on the evaluation scenario"),
        "selected_by": "aquashield ship " + " ".join(
            [*map(str, cfg.runs), "--name", cfg.name, "--dest", str(cfg.dest)]),
        "evaluation_scenario_targets": {
            "reached": reached, "episodes": cfg.eval_episodes,
            "candidates": {str(s[2]): s[0] for s in scored},
            "how": f"aquashield.evaluate.evaluate_policy(policy, 'evaluation', {cfg.eval_episodes}, seed={cfg.seed})"},
        "test_scenario_targets_unshielded_env": {
            **{k: test[k] for k in ("reached", "episodes", "collisions", "timeouts", "success_rate")},
            "how": (f"aquashield.evaluate.evaluate_policy(policy, 'test', {cfg.test_episodes}, seed={cfg.seed}): "
                    "AquaticNavEnv, the ONNX policy through runtime.policy.Policy")},
        "onnx_sha256": sha,
        "verification": summary.get("verification", []),
    }
    _install(run, cfg.dest, cfg.name, prov)
    return prov


def _install(run: Path, dest: Path, name: str, prov: dict) -> None:
    dest.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=dest))
    try:
        shutil.copyfile(run / "policy.onnx", stage / f"{name}.onnx")
        shutil.copyfile(run / "policy.shield", stage / f"{name}.shield")
        shutil.copytree(run / "report", stage / f"{name}_report")
        (stage / f"{name}.provenance.json").write_text(json.dumps(prov, indent=1) + "\n")
        for f in stage.rglob("*"):
            if f.is_file():
                with open(f, "rb") as fh:
                    os.fsync(fh.fileno())
        report = dest / f"{name}_report"
        if report.exists():  # a folder cannot replace a full one: move the old one into the stage
            os.replace(report, stage / "replaced_report")
        os.replace(stage / f"{name}_report", report)
        for suffix in (".onnx", ".shield", ".provenance.json"):
            os.replace(stage / f"{name}{suffix}", dest / f"{name}{suffix}")
    finally:
        shutil.rmtree(stage, ignore_errors=True)
