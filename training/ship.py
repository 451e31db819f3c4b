"""``aquashield ship``: makes one of several training runs the policy the product ships.

The candidates are the best-k models of each run (an ``aquashield train`` output folder:
its ``policy.onnx``, verified, with shield index and report, and the other models in
``best/``, the ones with the highest training success rate, as the paper selects them), or
with ``candidates="policy"`` each run's ``policy.onnx`` alone; with ``candidates="ensemble"``
all of the runs' best-k models together form one model whose output is the mean of theirs
(:mod:`aquashield.training.ensemble`), which is verified and tested like a single one. Every candidate flies the
evaluation scenario's fixed targets through the runtime's policy code; the one that reaches
the most is chosen (ties: the higher training success rate), as the paper selects a policy
on hand-designed targets rather than on the training curve. A chosen model other than the
run's ``policy.onnx`` is verified now, as training verifies its policy. The chosen policy
then sails the unseen test scenario, and its model, index, report and a provenance file (the
training command, commit, seed, budget, wall-clock, the selection and the test result) are
written into the policy folder as ``NAME.onnx``, ``NAME.shield``, ``NAME_report/`` and
``NAME.provenance.json``; every file is staged first and moved into place only when all of
them are ready.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aquashield.core.files import relative
from aquashield.training.options import SHIPPED_NAMES as NAMES
from aquashield.training.options import Candidates

CANDIDATES = tuple(c.value for c in Candidates)
"""Which models of each run compete (:class:`~aquashield.training.options.Candidates`): its best-k models
(``policy.onnx`` among them) or ``policy.onnx`` alone; or, ``ensemble``, none competes: every best-k model
of every run joins one averaging ensemble. Shipped policy names (``NAMES``): a run of a discrete policy
(value-based, or distill --student discrete) fills ``discrete``, a run of a continuous one ``continuous``."""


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
    test_episodes: int = 300
    """Episodes on the unseen test scenario, flown unshielded and then shielded (enough for a
    standard error near 2 points on a success rate near 90 %)."""
    seed: int = 0
    run_by: str | None = None
    """The command that trained the runs (a benchmark), recorded beside each run's own."""
    candidates: Candidates = Candidates.BEST_K
    verify_timeout_s: float = 30.0
    """Seconds per property when the chosen model is not the run's verified ``policy.onnx``."""
    workers: int = 2
    min_certified: float = 0.99
    """The least share of every property's box that must be proven to hold (the certificate)."""
    allow_uncertified: bool = False
    """Ship a policy below ``min_certified`` anyway (the provenance says it is uncertified)."""

    def __post_init__(self):
        if not 0.0 <= self.min_certified <= 1.0:
            raise ShipError(f"--min-certified {self.min_certified} must lie in [0, 1] (a share of each property's box)")


def _certificate_of(cfg: ShipConfig, verification: list[dict]) -> dict:
    """The certificate (:func:`aquashield.training.train.certificate`) with whether it passes ``cfg.min_certified``."""
    from aquashield.training.train import certificate

    cert = certificate(verification)
    cert["required_share"] = cfg.min_certified
    cert["certified"] = cert["least_proven_share"] >= cfg.min_certified
    return cert


def _refusal(cfg: ShipConfig, model: Path, cert: dict) -> str:
    short = ", ".join(f"{name} {100 * p['proven_share']:.2f} %" for name, p in cert["properties"].items()
                      if p["proven_share"] < cfg.min_certified)
    return (f"{model} is proven safe on less than {100 * cfg.min_certified:g} % of its property boxes ({short}); "
            "train it with certified training (aquashield train --algo distill --certified-weight 1), give the "
            "verifier more time (--verify-timeout), or ship it uncertified with --allow-uncertified")


def check_certificate(cfg: ShipConfig, model: Path, verification: list[dict]) -> dict:
    """The model's certificate; refuses one below ``cfg.min_certified`` unless ``cfg.allow_uncertified``."""
    cert = _certificate_of(cfg, verification)
    if not cert["certified"] and not cfg.allow_uncertified:
        raise ShipError(_refusal(cfg, model, cert))
    return cert


def _candidate(run: Path, name: str) -> dict:
    from aquashield.training.train import Algo  # torch: only when shipping, not for the CLI's parser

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
    action = summary.get("action", "discrete" if Algo(algo).value_based else "continuous")  # (not recorded before)
    if action != name:
        fits = [a.value for a in Algo if a.value_based == (name == "discrete") and a is not Algo.DISTILL]
        raise ShipError(f"run {run} trained a {action} policy ({algo}), not a {name} one "
                        f"(use a run of {', '.join(fits)} or of distill --student {name})")
    return summary


def run_scenario(summary: dict) -> str:
    """The scenario a run trained on (runs from before the summary recorded it trained on the default)."""
    return summary.get("scenario", "training")


def train_command(run: Path, summary: dict) -> str:
    """The ``aquashield train`` command that produced ``run`` (its settings that change the result)."""
    scenario = run_scenario(summary)
    return (f"aquashield train --algo {summary['algo']} --arch {summary['arch']} --seed {summary['seed']} "
            f"--episodes {summary['episodes']}" + ("" if scenario == "training" else f" --scenario {scenario}")
            + (f" --collision-margin {summary['collision_margin_m']}" if summary.get("collision_margin_m") is not None
               else "")
            + (f" --teacher {summary['teacher']['file']}" if summary.get("teacher") else "")
            + (f" --student {summary['action']}" if summary["algo"] == "distill" and "action" in summary else "")
            + (" --leg-brake" if summary.get("leg_brake") else "")
            + f" --out {relative(run)}")


def candidate_models(run: Path, candidates: str = "best-k") -> list[Path]:
    """The run's competing models: ``policy.onnx`` first, then the best-k models that differ from it."""
    policy = run / "policy.onnx"
    if candidates == "policy":
        return [policy]
    same = policy.read_bytes()
    return [policy, *(m for m in sorted((run / "best").glob("*.onnx")) if m.read_bytes() != same)]


def ship(cfg: ShipConfig, log=print) -> dict:
    """Selects, tests and installs the policy; returns its provenance."""
    from aquashield.runtime.policy import Policy
    from aquashield.sim_fmu.evaluate import evaluate_policy

    _check_name_and_timeout(cfg.name, cfg.verify_timeout_s)
    if not cfg.runs:
        raise ShipError("no candidate runs given")
    if cfg.candidates not in CANDIDATES:
        raise ShipError(f"candidates {cfg.candidates!r} is not one of {', '.join(CANDIDATES)}")
    summaries = [_candidate(r, cfg.name) for r in cfg.runs]
    if cfg.candidates == "ensemble":
        return _ship_ensemble(cfg, summaries, log)
    scored = []
    for run, summary in zip(cfg.runs, summaries, strict=True):
        for model in candidate_models(run, cfg.candidates):
            pol = Policy(model)
            if pol.discrete != (cfg.name == "discrete"):
                raise ShipError(f"{model} is not a {cfg.name} policy")
            training_rate = float(pol.metadata.get("aquashield.success_rate", summary["final_success_rate"]))
            ev = evaluate_policy(model, "evaluation", cfg.eval_episodes, cfg.seed)
            log(f"{model}: {ev['reached']}/{cfg.eval_episodes} evaluation targets, training success "
                f"{training_rate:.2f}")
            scored.append((ev["reached"], training_rate, model, run, summary))
    ranked = sorted(scored, key=lambda s: (s[0], s[1]), reverse=True)
    cfg.dest.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{cfg.name}.", dir=cfg.dest))
    try:
        refused: list[tuple[Path, dict]] = []
        for n, chosen in enumerate(ranked):
            _, _, model, run, summary = chosen
            log(f"chosen {model}" if not refused else f"next best: {model}")
            recorded = summary.get("verification", [])
            if model == run / "policy.onnx" and recorded and all(
                    row.get("timeout_s") == cfg.verify_timeout_s for row in recorded):
                index, report, verification = run / "policy.shield", run / "report", recorded
                verified_by = "aquashield train (the run's own verification)"
            else:  # another model of the run, or the run's policy verified on another budget
                from aquashield.training.train import verify_policy

                why = ("its run verified it on another budget" if model == run / "policy.onnx"
                       else "it is not the run's verified policy.onnx")
                log(f"verifying {model} ({why})")
                index, report = stage / f"verified{n}.shield", stage / f"verified{n}_report"
                # _candidate checked that every run's algorithm makes the policy family cfg.name names
                verification = verify_policy(model, cfg.name == "discrete", run_scenario(summary),
                                             cfg.verify_timeout_s, cfg.workers, index, report)
                verified_by = (f"aquashield ship: aquashield.training.train.verify_policy, "
                               f"{cfg.verify_timeout_s:g} s per property, the state bounded over the "
                               f"{run_scenario(summary)!r} scenario's episode")
            cert = _certificate_of(cfg, verification)
            if cert["certified"] or cfg.allow_uncertified:
                break
            refused.append((model, cert))
            log(f"{model}: {_certificate_line(cert)}")
        else:
            best, cert = refused[0]
            others = len(refused) - 1
            raise ShipError(_refusal(cfg, best, cert) + (f"; none of the other {others} candidate(s) is certified "
                                                          "either" if others else ""))
        log(_certificate_line(cert))
        sha = hashlib.sha256(model.read_bytes()).hexdigest()
        test, shielded = _test_both(cfg, model, index, log)
        prov = _provenance(cfg, scored, chosen, test, shielded, sha, verification, verified_by)
        prov["certificate"] = cert
        if refused:
            prov["refused_uncertified"] = {relative(m): c["least_proven_share"] for m, c in refused}
        _install(stage, model, index, report, cfg.dest, cfg.name, prov)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return prov


def _check_name_and_timeout(name: str, verify_timeout_s: float) -> None:
    if name not in NAMES:
        raise ShipError(f"policy name {name!r} is not one of {', '.join(NAMES)}")
    if verify_timeout_s <= 0:
        raise ShipError(f"verify timeout {verify_timeout_s} must be positive (seconds per property)")


def _test_both(cfg: ShipConfig, model: Path, index: Path, log) -> tuple[dict, dict]:
    from aquashield.runtime.lookahead import LookaheadConfig
    from aquashield.sim_fmu.evaluate import evaluate_policy

    test = evaluate_policy(model, "test", cfg.test_episodes, cfg.seed)
    shielded = evaluate_policy(model, "test", cfg.test_episodes, cfg.seed, shield=index, lookahead=LookaheadConfig())
    log(f"test scenario: {test['reached']}/{cfg.test_episodes} targets unshielded, {shielded['reached']} shielded "
        f"({shielded['interventions']} interventions)")
    return test, shielded


def _ship_ensemble(cfg: ShipConfig, summaries: list[dict], log) -> dict:
    """Every best-k model of every run averaged into one, verified, tested and installed."""
    import onnx

    from aquashield.sim_fmu.evaluate import evaluate_policy
    from aquashield.training.ensemble import EnsembleError, average_models
    from aquashield.training.train import verify_policy

    members, runs, seen = [], [], set()
    for run in cfg.runs:
        for m in candidate_models(run):
            if (data := m.read_bytes()) not in seen:
                seen.add(data)
                members.append(m)
                runs.append(run)
    cfg.dest.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{cfg.name}.", dir=cfg.dest))
    try:
        try:
            ensemble = average_models(members)
        except EnsembleError as e:
            raise ShipError(str(e)) from None
        model = stage / "ensemble.onnx"
        onnx.save(ensemble, str(model))
        log(f"ensemble of {len(members)} models of {len(cfg.runs)} runs ({model.stat().st_size / 1e6:.1f} MB)")
        ev = evaluate_policy(model, "evaluation", cfg.eval_episodes, cfg.seed)
        index, report = stage / "verified.shield", stage / "verified_report"
        scenarios = {run_scenario(s) for s in summaries}
        verification = verify_policy(model, cfg.name == "discrete", sorted(scenarios)[0], cfg.verify_timeout_s,
                                     cfg.workers, index, report)
        cert = check_certificate(cfg, model, verification)
        log(_certificate_line(cert))
        test, shielded = _test_both(cfg, model, index, log)
        sha = hashlib.sha256(model.read_bytes()).hexdigest()
        listing = json.loads({p.key: p.value for p in ensemble.metadata_props}["aquashield.ensemble"])
        by_run = dict(zip(cfg.runs, summaries, strict=True))
        for entry, run in zip(listing, runs, strict=True):
            entry["command"] = train_command(run, by_run[run])
        algos = sorted({s["algo"] for s in summaries})
        prov = {
            "command": " ; ".join(train_command(r, s) for r, s in by_run.items()),
            **({"run_by": cfg.run_by} if cfg.run_by else {}),
            "commit": " ".join(sorted({s["commit"] for s in summaries})),
            "algorithm": algos[0] if len(algos) == 1 else "+".join(algos),
            "architecture": summaries[0]["arch"],
            "seed": ",".join(str(s["seed"]) for s in summaries),
            "episodes": sum(s["episodes"] for s in summaries),
            "steps": sum(s["steps"] for s in summaries),
            "wall_clock_s": round(sum(s["wall_s"] for s in summaries), 1),
            "training_success_rate": round(float(np.mean([float(e.get("success_rate", "nan")) for e in listing])), 4),
            "model": f"ensemble of {len(members)} models of {len(cfg.runs)} runs",
            "selected_as": ("the mean of the outputs of every best-k model (policy.onnx among them) of the runs, "
                            "one feed-forward model (aquashield.training.ensemble.average_models)"),
            "selected_by": _ship_command(cfg),
            "members": listing,
            "evaluation_scenario_targets": {
                "reached": ev["reached"], "episodes": cfg.eval_episodes,
                "how": (f"aquashield.sim_fmu.evaluate.evaluate_policy(policy, 'evaluation', {cfg.eval_episodes}, "
                        f"seed={cfg.seed})")},
            **_test_records(cfg, test, shielded),
            "onnx_sha256": sha,
            "verification": verification,
            "verified_by": (f"aquashield ship: aquashield.training.train.verify_policy, {cfg.verify_timeout_s:g} s "
                            "per property"),
            "certificate": cert,
        }
        _install(stage, model, index, report, cfg.dest, cfg.name, prov)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return prov


def _certificate_line(cert: dict) -> str:
    per = ", ".join(f"{name} {100 * p['proven_share']:.2f} %" for name, p in cert["properties"].items())
    verdict = "certified" if cert["certified"] else "UNCERTIFIED"
    return f"certificate: proven {per} (required {100 * cert['required_share']:g} %): {verdict}"


def _ship_command(cfg: ShipConfig) -> str:
    """The ``aquashield ship`` command that makes this selection."""
    return "aquashield ship " + " ".join(
        [*map(relative, cfg.runs), "--name", cfg.name, "--dest", relative(cfg.dest), "--candidates", cfg.candidates,
         "--verify-timeout", f"{cfg.verify_timeout_s:g}",
         *([] if cfg.min_certified == 0.99 else ["--min-certified", f"{cfg.min_certified:g}"]),
         *(["--allow-uncertified"] if cfg.allow_uncertified else [])])


def _test_records(cfg: ShipConfig, test: dict, shielded: dict) -> dict:
    """The provenance's test records: the evaluations' figures (the leg brake they flew among
    them) and how they were taken."""
    return {
        "test_scenario_targets_unshielded_env": {
            **{k: v for k, v in test.items() if k != "steps"},
            "how": (f"aquashield.sim_fmu.evaluate.evaluate_policy(policy, 'test', {cfg.test_episodes}, "
                    f"seed={cfg.seed}): AquaticNavEnv, the ONNX policy through aquashield.runtime.policy.Policy, "
                    "the vehicle's leg brake as leg_brake")},
        "test_scenario_targets_shielded_env": {
            **{k: v for k, v in shielded.items() if k != "steps"},
            "how": (f"aquashield.sim_fmu.evaluate.evaluate_policy(policy, 'test', {cfg.test_episodes}, "
                    f"seed={cfg.seed}, shield=index, lookahead=LookaheadConfig()): both shield layers as the daemon "
                    "flies them (the properties through aquashield.runtime.guard.ShieldGuard, then the lookahead), "
                    "the leg brake as leg_brake; "
                    "each episode also flown unshielded from the same snapshot (unshielded_paired, "
                    "shield_caused_collisions, shield_prevented_collisions)")},
    }


def _provenance(cfg: ShipConfig, scored: list[tuple], chosen: tuple, test: dict, shielded: dict, sha: str,
                verification: list, verified_by: str) -> dict:
    """``scored`` and ``chosen``: (evaluation targets, training success, model, run, summary)."""
    reached, training_rate, model, run, summary = chosen
    which = "policy.onnx of the run" if model == run / "policy.onnx" else f"{model.relative_to(run)} of the run"
    n_runs = len({s[3] for s in scored})
    prov = {
        "command": train_command(run, summary),
        **({"run_by": cfg.run_by} if cfg.run_by else {}),
        "commit": summary["commit"],
        "algorithm": summary["algo"],
        "architecture": summary["arch"],
        **({"teacher": summary["teacher"]} if summary.get("teacher") else {}),
        "seed": summary["seed"],
        "episodes": summary["episodes"],
        "steps": summary["steps"],
        "wall_clock_s": round(summary["wall_s"], 1),
        "training_success_rate": training_rate,
        "model": relative(model),
        "selected_as": (f"{which} (one of its best-k models by training success rate), chosen among {len(scored)} "
                        f"models of {n_runs} runs by targets reached on the evaluation scenario"),
        "selected_by": _ship_command(cfg),
        "evaluation_scenario_targets": {
            "reached": reached, "episodes": cfg.eval_episodes,
            "candidates": {relative(s[2]): s[0] for s in scored},
            "how": (f"aquashield.sim_fmu.evaluate.evaluate_policy(policy, 'evaluation', {cfg.eval_episodes}, "
                    f"seed={cfg.seed})")},
        **_test_records(cfg, test, shielded),
        "onnx_sha256": sha,
        "verification": verification,
        "verified_by": verified_by,
    }
    return prov


def _install(stage: Path, model: Path, index: Path, report: Path, dest: Path, name: str, prov: dict) -> None:
    """Stages the files as ``NAME.*`` in ``stage`` (a folder in ``dest``), then moves them into place."""
    shutil.copyfile(model, stage / f"{name}.onnx")
    shutil.copyfile(index, stage / f"{name}.shield")
    shutil.copytree(report, stage / f"{name}_report")
    (stage / f"{name}.provenance.json").write_text(json.dumps(prov, indent=1) + "\n")
    for f in stage.rglob("*"):
        if f.is_file():
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
    installed = dest / f"{name}_report"
    if installed.exists():  # a folder cannot replace a full one: move the old one into the stage
        os.replace(installed, stage / "replaced_report")
    os.replace(stage / f"{name}_report", installed)
    for suffix in (".onnx", ".shield", ".provenance.json"):
        os.replace(stage / f"{name}{suffix}", dest / f"{name}{suffix}")


@dataclass(frozen=True)
class ReshieldConfig:
    name: str
    """``discrete`` or ``continuous``: the installed policy to verify again."""
    why: str
    """Why the index is rebuilt (the properties changed, say), for the provenance."""
    dest: Path = Path("policies")
    test_episodes: int = 300
    seed: int = 0
    verify_timeout_s: float = 30.0
    workers: int = 2
    scenario: str = "training"
    """The scenario whose episode length bounds a recurrent policy's state (the one it trained on)."""


def reshield(cfg: ReshieldConfig, log=print) -> dict:
    """Verifies an installed policy again against the current property file of its family
    (:func:`aquashield.training.train.property_file`), flies the test scenario again with the new index,
    and installs the index, report and provenance; the model is unchanged. The provenance
    keeps the verification and test records it replaces (and an earlier rebuild's record)
    under ``reshielded.before``, with the reason, the commit that replaced them and each
    property's hash as the index header records it (of its boxes and conditions, not the
    file's comments). Returns the provenance."""
    from aquashield.training.train import git_commit, property_file, verify_policy

    _check_name_and_timeout(cfg.name, cfg.verify_timeout_s)
    if not cfg.why.strip():
        raise ShipError("say why the index is rebuilt (--why), for the provenance")
    model, prov_path = cfg.dest / f"{cfg.name}.onnx", cfg.dest / f"{cfg.name}.provenance.json"
    for f in (model, prov_path):
        if not f.is_file():
            raise ShipError(f"{f}: no such file; reshield rebuilds the index of a policy that `aquashield ship` "
                            "installed (its model and provenance)")
    try:
        prov = json.loads(prov_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ShipError(f"{prov_path}: not a provenance file ({e}); restore it from version control") from e
    sha = hashlib.sha256(model.read_bytes()).hexdigest()
    if prov.get("onnx_sha256") != sha:
        raise ShipError(f"{prov_path} records model {prov.get('onnx_sha256')}, {model} is {sha}: the provenance is "
                        "not this model's; ship the model again instead")
    spec = property_file(cfg.name == "discrete")
    stage = Path(tempfile.mkdtemp(prefix=f".{cfg.name}.", dir=cfg.dest))
    try:
        index, report = stage / "verified.shield", stage / "verified_report"
        log(f"verifying {model} against {spec}")
        verification = verify_policy(model, cfg.name == "discrete", cfg.scenario, cfg.verify_timeout_s, cfg.workers,
                                     index, report)
        ship_cfg = ShipConfig([], cfg.name, cfg.dest, test_episodes=cfg.test_episodes, seed=cfg.seed)
        test, shielded = _test_both(ship_cfg, model, index, log)
        records = _test_records(ship_cfg, test, shielded)
        # an earlier rebuild's record goes into this one's, so that a second rebuild loses nothing
        before = {k: prov[k] for k in ("verification", "verified_by", "certificate", *records, "reshielded")
                  if k in prov}
        prov |= records
        prov["verification"] = verification
        prov["certificate"] = _certificate_of(ship_cfg, verification)  # recorded, never refused: the model stays
        log(_certificate_line(prov["certificate"]))
        prov["verified_by"] = (f"aquashield reshield: aquashield.training.train.verify_policy, "
                               f"{cfg.verify_timeout_s:g} s per property, the state bounded over the "
                               f"{cfg.scenario!r} scenario's episode")
        prov["reshielded"] = {"why": cfg.why, "commit": git_commit(), "properties": spec.name,
                              "properties_sha256": _property_hashes(spec), "before": before}
        _install(stage, model, index, report, cfg.dest, cfg.name, prov)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return prov


def _property_hashes(spec: Path) -> dict[str, str]:
    """Each property's SHA-256 as :mod:`aquashield.core.index` records it in the index header."""
    from aquashield.shield.spec import load_decision_properties

    return {p.name: p.sha256() for p in load_decision_properties(spec)}
