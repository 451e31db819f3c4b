"""``aquashield ship``: the run that reaches most evaluation targets is installed with a
provenance that matches its files."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path
from unittest.mock import ANY

import numpy as np
import onnxruntime as ort
import pytest

from aquashield.core.files import relative
from aquashield.core.index import load_index
from aquashield.runtime.lookahead import LookaheadConfig
from aquashield.shield.spec import load_decision_properties
from aquashield.sim_fmu.evaluate import evaluate_policy
from aquashield.training.nets import Arch
from aquashield.training.ppo import PPOConfig
from aquashield.training.rainbow import RainbowConfig
from aquashield.training.ship import ReshieldConfig, ShipConfig, ShipError, reshield, ship, train_command
from aquashield.training.train import Algo, TrainConfig, property_file, train


def _run(out: Path, algo: Algo, seed: int, verify: bool = True) -> Path:
    """A short run; extended once with --resume so that its best/ holds two models (a run
    keeps best models from the point where its success window is full)."""
    for episodes, resume in ((8, False), (16, True)):
        train(TrainConfig(algo, out, Arch.MLP, seed=seed, episodes=episodes, resume=resume, num_envs=4,
                          checkpoint_every=8, best_k=2, verify=verify, verify_timeout_s=1.0, workers=1,
                          progress=False, rainbow=RainbowConfig(buffer=2000, learning_starts=200, batch=32),
                          ppo=PPOConfig(rollout=32, minibatch=64, epochs=2)))
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("ship")
    return [_run(root / f"per_s{s}", Algo.PER, s) for s in (0, 1)], root


def _models(run: Path) -> list[Path]:
    policy = (run / "policy.onnx").read_bytes()
    return [run / "policy.onnx", *(m for m in sorted((run / "best").glob("*.onnx")) if m.read_bytes() != policy)]


def test_the_best_model_on_the_evaluation_targets_is_installed(runs):
    candidates, root = runs
    dest = root / "policies"
    prov = ship(ShipConfig(candidates, "discrete", dest, eval_episodes=4, test_episodes=4, run_by="pytest",
                           verify_timeout_s=1.0, workers=1, allow_uncertified=True), log=lambda _m: None)
    reached = {relative(m): evaluate_policy(m, "evaluation", 4, 0)["reached"] for r in candidates for m in _models(r)}
    assert len(reached) > len(candidates)  # the best-k models compete, not only each run's policy.onnx
    assert prov["evaluation_scenario_targets"]["candidates"] == reached
    model = Path(prov["model"])
    assert reached[str(model)] == max(reached.values()) and not model.is_absolute()  # no machine's paths
    assert prov["command"].endswith("--out " + str(model.parent if model.name == "policy.onnx" else model.parents[1]))
    onnx_bytes = (dest / "discrete.onnx").read_bytes()
    assert onnx_bytes == model.read_bytes()
    sha = hashlib.sha256(onnx_bytes).hexdigest()
    assert prov["onnx_sha256"] == sha
    load_index(dest / "discrete.shield", sha)  # the index belongs to the installed model
    assert (dest / "discrete_report" / "report.md").exists()
    on_disk = json.loads((dest / "discrete.provenance.json").read_text())
    assert on_disk == prov and prov["run_by"] == "pytest" and prov["algorithm"] == "per"
    test = evaluate_policy(dest / "discrete.onnx", "test", 4, 0)
    assert prov["test_scenario_targets_unshielded_env"]["reached"] == test["reached"]
    shielded = evaluate_policy(dest / "discrete.onnx", "test", 4, 0, shield=dest / "discrete.shield",
                               lookahead=LookaheadConfig())  # both layers, as the daemon flies them
    shielded.pop("steps")
    brake = {"angle_deg": 60.0, "stop_speed_mps": 0.3, "max_s": 3.0}  # the vehicle's leg brake, as it flew
    assert prov["test_scenario_targets_shielded_env"] == {**shielded, "leg_brake": brake, "how": ANY}
    assert not [p for p in dest.iterdir() if p.name.startswith(".")]  # no staging left behind
    chosen_run = Path(prov["command"].split("--out ")[1])
    other = next(r for r in candidates if r != chosen_run)
    ship(ShipConfig([other], "discrete", dest, eval_episodes=4, test_episodes=4, candidates="policy",
                    min_certified=0.0, verify_timeout_s=1.0), log=lambda _m: None)
    assert (dest / "discrete.onnx").read_bytes() == (other / "policy.onnx").read_bytes()
    assert (dest / "discrete_report" / "report.md").read_bytes() == (other / "report" / "report.md").read_bytes()
    assert not [p for p in dest.iterdir() if p.name.startswith(".")]


def _steer_to(monkeypatch, target: Path) -> None:
    """The real evaluation, with ``target`` reaching one target more than it has episodes, so
    that the selection picks it."""
    import aquashield.sim_fmu.evaluate

    real = aquashield.sim_fmu.evaluate.evaluate_policy

    def steered(policy, scenario="test", episodes=48, seed=0, shield=None, **kw):
        out = real(policy, scenario, episodes, seed, shield=shield, **kw)
        return {**out, "reached": episodes + 1} if Path(policy) == target else out

    monkeypatch.setattr(aquashield.sim_fmu.evaluate, "evaluate_policy", steered)


def test_a_chosen_best_k_model_is_verified_before_it_ships(runs, monkeypatch, tmp_path):
    """The selection is steered to a model in best/ (the real evaluation is tested above); the
    real verifier must then make its index and report."""
    candidates, _ = runs
    run = candidates[0]
    target = _models(run)[1]
    _steer_to(monkeypatch, target)
    prov = ship(ShipConfig([run], "discrete", tmp_path, eval_episodes=2, test_episodes=2, verify_timeout_s=1.0,
                           workers=1, allow_uncertified=True), log=lambda _m: None)
    assert prov["model"] == relative(target) and "aquashield ship" in prov["verified_by"]
    sha = hashlib.sha256(target.read_bytes()).hexdigest()
    assert (tmp_path / "discrete.onnx").read_bytes() == target.read_bytes()
    load_index(tmp_path / "discrete.shield", sha)
    trained = json.loads((run / "summary.json").read_text())["verification"]
    assert {v["property"] for v in prov["verification"]} == {v["property"] for v in trained}
    assert (tmp_path / "discrete_report" / "report.md").read_text() != (run / "report" / "report.md").read_text()


def test_a_runs_policy_verified_on_another_budget_is_verified_again(runs, monkeypatch, tmp_path):
    """The certificate is taken on the ship's budget: a run verified on another one (or by an
    older verifier, for its own budget) is verified again."""
    candidates, _ = runs
    run = candidates[0]
    target = run / "policy.onnx"
    _steer_to(monkeypatch, target)
    prov = ship(ShipConfig([run], "discrete", tmp_path, eval_episodes=2, test_episodes=2, verify_timeout_s=2.0,
                           workers=1, allow_uncertified=True), log=lambda _m: None)
    assert prov["model"] == relative(target) and "aquashield ship" in prov["verified_by"]
    assert {v["timeout_s"] for v in prov["verification"]} == {2.0}


def test_an_ensemble_of_every_best_k_model_is_verified_tested_and_installed(runs, tmp_path):
    candidates, _ = runs
    prov = ship(ShipConfig(candidates, "discrete", tmp_path, eval_episodes=2, test_episodes=3, candidates="ensemble",
                           verify_timeout_s=1.0, workers=1, allow_uncertified=True), log=lambda _m: None)
    members = [m for r in candidates for m in _models(r)]
    assert [e["model"] for e in prov["members"]] == [relative(m) for m in members]
    assert all(e["command"].startswith("aquashield train --algo per") for e in prov["members"])
    installed = tmp_path / "discrete.onnx"
    sha = hashlib.sha256(installed.read_bytes()).hexdigest()
    assert prov["onnx_sha256"] == sha and prov["algorithm"] == "per" and prov["seed"] == "0,1"
    load_index(tmp_path / "discrete.shield", sha)  # verified as the ensemble, not as a member
    x = np.random.default_rng(0).random((20, 17)).astype(np.float32)
    q = [ort.InferenceSession(str(m)).run(None, {"obs": x})[0] for m in (installed, *members)]
    assert np.allclose(q[0], np.mean(q[1:], axis=0), atol=1e-5)
    test = evaluate_policy(installed, "test", 3, 0)
    assert prov["test_scenario_targets_unshielded_env"]["reached"] == test["reached"]
    assert json.loads((tmp_path / "discrete.provenance.json").read_text()) == prov
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_a_policy_below_the_certified_share_is_refused_with_its_figures(runs, tmp_path):
    candidates, _ = runs
    run = candidates[0]
    with pytest.raises(ShipError, match=r"proven safe on less than 99 % of its property boxes \(theta0 [0-9.]+ %.*"
                                        r"--allow-uncertified"):
        ship(ShipConfig([run], "discrete", tmp_path / "dest", candidates="policy", eval_episodes=2, test_episodes=2,
                        verify_timeout_s=1.0), log=lambda _m: None)
    assert not (tmp_path / "dest" / "discrete.onnx").exists()
    prov = ship(ShipConfig([run], "discrete", tmp_path / "dest", candidates="policy", eval_episodes=2,
                           test_episodes=2, allow_uncertified=True, verify_timeout_s=1.0), log=lambda _m: None)
    cert = prov["certificate"]
    trained = json.loads((run / "summary.json").read_text())["verification"]
    assert cert["certified"] is False and cert["required_share"] == 0.99
    assert set(cert["properties"]) == {v["property"] for v in trained}
    assert cert["least_proven_share"] == pytest.approx(min(1 - v["violation_upper"] for v in trained), abs=1e-6)
    assert cert["least_proven_share"] < 0.99
    assert "--allow-uncertified" in prov["selected_by"]


def test_an_uncertified_best_candidate_gives_way_to_the_next_certified_one(runs, monkeypatch, tmp_path):
    """The evaluation is steered so that run 0's policy.onnx ranks first; run 1 is a copy whose
    recorded verification proves every property (its policy.onnx then ranks second)."""
    import shutil

    import aquashield.sim_fmu.evaluate

    candidates, _ = runs
    first = candidates[0] / "policy.onnx"
    certified = shutil.copytree(candidates[1], tmp_path / "certified_run")
    summary = json.loads((certified / "summary.json").read_text())
    summary["verification"] = [{**v, "result": "holds", "violation_lower": 0.0, "violation_upper": 0.0}
                               for v in summary["verification"]]
    (certified / "summary.json").write_text(json.dumps(summary))
    real = aquashield.sim_fmu.evaluate.evaluate_policy

    def steered(policy, scenario="test", episodes=48, seed=0, shield=None, **kw):
        out = real(policy, scenario, episodes, seed, shield=shield, **kw)
        rank = {first: 3, certified / "policy.onnx": 2}.get(Path(policy), 0)
        return {**out, "reached": episodes + rank} if scenario == "evaluation" else out

    monkeypatch.setattr(aquashield.sim_fmu.evaluate, "evaluate_policy", steered)
    prov = ship(ShipConfig([candidates[0], certified], "discrete", tmp_path / "dest", candidates="policy",
                           eval_episodes=2, test_episodes=2, verify_timeout_s=1.0), log=lambda _m: None)
    assert prov["model"] == relative(certified / "policy.onnx")
    assert prov["certificate"]["certified"] and prov["certificate"]["least_proven_share"] == 1.0
    assert list(prov["refused_uncertified"]) == [relative(first)]
    assert (tmp_path / "dest" / "discrete.onnx").read_bytes() == (certified / "policy.onnx").read_bytes()


def test_unusable_runs_are_refused_with_the_fix(runs, tmp_path):
    candidates, _ = runs
    with pytest.raises(ShipError, match=r"trained a discrete policy \(per\), not a continuous one"):
        ship(ShipConfig(candidates[:1], "continuous", tmp_path), log=lambda _m: None)
    unverified = _run(tmp_path / "rainbow", Algo.RAINBOW, 0, verify=False)
    with pytest.raises(ShipError, match="without --no-verify"):
        ship(ShipConfig([unverified], "discrete", tmp_path / "dest"), log=lambda _m: None)
    assert not (tmp_path / "dest").exists()
    r = subprocess.run([sys.executable, "-m", "aquashield.cli", "ship", str(tmp_path / "missing"), "--name", "discrete",
                        "--dest", str(tmp_path / "dest")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not a finished, verified training run" in r.stderr
    assert "Traceback" not in r.stderr


def test_the_recorded_train_command_gives_a_collision_margin_where_the_run_had_one():
    summary = {"algo": "per", "arch": "mlp", "seed": 1, "episodes": 2000, "scenario": "training"}
    base = "aquashield train --algo per --arch mlp --seed 1 --episodes 2000"
    assert train_command(Path("runs/per_s1"), summary) == f"{base} --out runs/per_s1"
    assert (train_command(Path("runs/per_s1"), summary | {"collision_margin_m": None})
            == f"{base} --out runs/per_s1")
    assert (train_command(Path("runs/per_s1"), summary | {"collision_margin_m": 0.3})
            == f"{base} --collision-margin 0.3 --out runs/per_s1")


SHIPPED = Path(__file__).resolve().parents[2] / "policies"


def _installed(dest: Path, name: str) -> Path:
    """A copy of the shipped policy ``name`` (model, index, report, provenance) in ``dest``."""
    import shutil

    dest.mkdir()
    for suffix in (".onnx", ".shield", ".provenance.json"):
        shutil.copyfile(SHIPPED / f"{name}{suffix}", dest / f"{name}{suffix}")
    shutil.copytree(SHIPPED / f"{name}_report", dest / f"{name}_report")
    return dest


def test_reshield_verifies_the_installed_model_against_the_properties_as_they_are_now(tmp_path, monkeypatch):
    dest = _installed(tmp_path / "policies", "continuous")
    old = json.loads((dest / "continuous.provenance.json").read_text())
    # A changed property file: theta0 narrowed to target bearings from -0.5 (its lower box's last entry).
    spec = tmp_path / "changed.toml"
    spec.write_text(property_file(False).read_text().replace(
        "0.24, 0.24, 0.24, 0.24, 0.24, 0.00, -1.00]", "0.24, 0.24, 0.24, 0.24, 0.24, 0.00, -0.50]", 1))
    monkeypatch.setattr("aquashield.training.train.property_file", lambda discrete: spec)
    model = (dest / "continuous.onnx").read_bytes()
    prov = reshield(ReshieldConfig("continuous", "pytest: theta0 narrowed", dest, test_episodes=3,
                                   verify_timeout_s=1.0, workers=1), log=lambda _m: None)
    assert (dest / "continuous.onnx").read_bytes() == model  # the model is unchanged
    index = load_index(dest / "continuous.shield", hashlib.sha256(model).hexdigest())
    for tree, prop in zip(index.trees, load_decision_properties(spec), strict=True):
        assert tree.property == prop.name
        assert [(lo, hi) for lo, hi in tree.roots] == [(lo.tolist(), hi.tolist()) for lo, hi in prop.boxes]
    assert index.trees[0].roots[0][0][16] == -0.5 and index.trees[1].roots[0][0][16] == -1.0
    on_disk = json.loads((dest / "continuous.provenance.json").read_text())
    assert on_disk == prov
    assert prov["reshielded"]["why"] == "pytest: theta0 narrowed"
    assert prov["reshielded"]["properties_sha256"] == {  # as the index header records them
        p.name: hashlib.sha256(p.text().encode()).hexdigest() for p in load_decision_properties(spec)}
    before = prov["reshielded"]["before"]
    assert before["verification"] == old["verification"]
    assert before["test_scenario_targets_shielded_env"] == old["test_scenario_targets_shielded_env"]
    assert prov["command"] == old["command"] and prov["onnx_sha256"] == old["onnx_sha256"]
    shielded = evaluate_policy(dest / "continuous.onnx", "test", 3, 0, shield=dest / "continuous.shield",
                               lookahead=LookaheadConfig())
    shielded.pop("steps")
    assert prov["test_scenario_targets_shielded_env"] == {**shielded, "how": ANY}
    assert [v["property"] for v in prov["verification"]] == ["theta0", "theta1", "theta2"]
    assert not [p for p in dest.iterdir() if p.name.startswith(".")]  # no staging left behind
    again = reshield(ReshieldConfig("continuous", "pytest: again", dest, test_episodes=3, verify_timeout_s=1.0,
                                    workers=1), log=lambda _m: None)
    assert again["reshielded"]["why"] == "pytest: again"
    assert again["reshielded"]["before"]["reshielded"] == prov["reshielded"]  # the first rebuild's record is kept


def test_reshield_refuses_a_policy_it_cannot_trust_with_the_fix(tmp_path):
    dest = _installed(tmp_path / "policies", "continuous")
    with pytest.raises(ShipError, match="--why"):
        reshield(ReshieldConfig("continuous", "  ", dest), log=lambda _m: None)
    with pytest.raises(ShipError, match=r"discrete\.onnx: no such file"):
        reshield(ReshieldConfig("discrete", "x", dest), log=lambda _m: None)
    prov = dest / "continuous.provenance.json"
    good = prov.read_text()
    prov.write_text(good.replace('"onnx_sha256": "', '"onnx_sha256": "0', 1))
    with pytest.raises(ShipError, match="the provenance is not this model's"):
        reshield(ReshieldConfig("continuous", "x", dest), log=lambda _m: None)
    prov.write_text(good[:100])
    r = subprocess.run([sys.executable, "-m", "aquashield.cli", "reshield", "--name", "continuous", "--why", "x",
                        "--dest", str(dest)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not a provenance file" in r.stderr and "Traceback" not in r.stderr
    assert prov.read_text() == good[:100]  # nothing was replaced
