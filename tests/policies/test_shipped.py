"""The shipped policies: their indexes belong to them, their provenance is complete, and they
still reach the recorded success rate on the unseen test scenario."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from aquashield.core.index import load_index
from aquashield.shield.spec import load_decision_properties
from aquashield.training.train import property_file

POLICIES = Path(__file__).resolve().parents[2] / "policies"
TEACHER = POLICIES / "teacher" / "discrete.onnx"


@pytest.mark.parametrize("name", ["discrete", "continuous"])
def test_index_and_provenance_match_the_model(name):
    onnx_path = POLICIES / f"{name}.onnx"
    sha = hashlib.sha256(onnx_path.read_bytes()).hexdigest()
    index = load_index(POLICIES / f"{name}.shield", sha)  # refuses an index of another model
    assert {t.property for t in index.trees} == {"theta0", "theta1", "theta2"}
    prov = json.loads((POLICIES / f"{name}.provenance.json").read_text())
    assert prov["onnx_sha256"] == sha
    for key in ("command", "commit", "seed", "episodes", "wall_clock_s", "test_scenario_targets_unshielded_env",
                "test_scenario_targets_shielded_env"):
        assert key in prov, key
    # both are students of the PER ensemble kept as policies/teacher/discrete.onnx
    assert prov["algorithm"] == "distill"
    assert prov["teacher"]["sha256"] == hashlib.sha256(TEACHER.read_bytes()).hexdigest()
    assert (POLICIES / f"{name}_report" / "report.md").exists()


def test_the_teacher_is_the_per_ensemble_with_its_own_index():
    sha = hashlib.sha256(TEACHER.read_bytes()).hexdigest()
    load_index(TEACHER.with_suffix(".shield"), sha)
    prov = json.loads(TEACHER.with_suffix(".provenance.json").read_text())
    assert prov["onnx_sha256"] == sha and prov["algorithm"] == "per"
    assert prov["selected_as"].startswith("the mean of the outputs of every best-k model")


@pytest.mark.parametrize("name", ["discrete", "continuous", "teacher/discrete"])
def test_index_is_over_the_properties_as_they_are_now(name):
    sha = hashlib.sha256((POLICIES / f"{name}.onnx").read_bytes()).hexdigest()
    trees = {t.property: t for t in load_index(POLICIES / f"{name}.shield", sha).trees}
    for prop in load_decision_properties(property_file(name.endswith("discrete"))):
        boxes = [(lo.tolist(), hi.tolist()) for lo, hi in prop.boxes]
        assert [(lo, hi) for lo, hi in trees[prop.name].roots] == boxes, (
            f"policies/{name}.shield was built for other {prop.name} boxes than the property file's; rebuild it with "
            f"`aquashield reshield --name {Path(name).name} --dest {(POLICIES / name).parent} --why ...`")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["discrete", "continuous"])
@pytest.mark.parametrize("shielded", [False, True], ids=["unshielded", "shielded"])
def test_shipped_policy_still_reaches_its_recorded_success_rate(name, shielded):
    from aquashield.sim_fmu.evaluate import evaluate_policy

    key = "test_scenario_targets_shielded_env" if shielded else "test_scenario_targets_unshielded_env"
    prov = json.loads((POLICIES / f"{name}.provenance.json").read_text())[key]
    from aquashield.core.contract import LegBrake
    from aquashield.runtime.lookahead import LookaheadConfig

    brake = LegBrake(**prov["leg_brake"]) if "leg_brake" in prov else None  # as it was measured
    lookahead = LookaheadConfig(**prov["lookahead"]) if prov.get("lookahead") else None  # the layers it flew
    r = evaluate_policy(POLICIES / f"{name}.onnx", "test", prov["episodes"], 0,
                        shield=POLICIES / f"{name}.shield" if shielded else None, leg_brake=brake, lookahead=lookahead)
    # identical on the machine that shipped it; another libm may fork a trajectory
    assert abs(r["reached"] - prov["reached"]) <= max(3, prov["episodes"] // 30), (r, prov)
