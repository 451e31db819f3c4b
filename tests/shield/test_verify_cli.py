"""`aquashield verify` as a real process: JSON, exit codes, index, report."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from aquashield.core.index import load_index
from aquashield.shield.network import load_onnx
from tests.shield.nets import mlp

EXE = [sys.executable, "-m", "aquashield.cli", "verify"]


def run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([*EXE, *map(str, args)], capture_output=True, text=True, timeout=300)


def test_vnnlib_holds_and_violated_have_their_exit_codes(benchmarks):
    cp = benchmarks / "cartpole"
    out = run(cp / "cartpole.onnx", cp / "vnnlib/cartpole_case_safe_14.vnnlib", "--json", "--workers", "1")
    assert out.returncode == 0, out.stderr
    obj = json.loads(out.stdout)
    assert obj["result"] == "holds" and obj["counterexample"] is None
    assert set(obj) >= {"violation_lower", "violation_upper", "boxes", "seconds", "method"}
    out = run(cp / "cartpole.onnx", cp / "vnnlib/cartpole_case_unsafe_42.vnnlib", "--json", "--workers", "1")
    assert out.returncode == 1, out.stderr
    obj = json.loads(out.stdout)
    assert obj["result"] == "violated" and len(obj["counterexample"]) == 4


def test_decision_properties_write_an_index_and_a_report(tmp_path):
    model = mlp(tmp_path / "p.onnx", [17, 24, 24, 7], ["Relu", "Relu"], seed=1)
    out = run(model, "shield/properties/paper_discrete.toml", "--json", "--timeout", "3", "--workers", "1",
              "--index", tmp_path / "p.shield", "--report", tmp_path / "rep")
    assert out.returncode in (0, 1, 3), out.stderr
    obj = json.loads(out.stdout)
    assert [p["property"] for p in obj["properties"]] == ["theta0", "theta1", "theta2"]
    for p in obj["properties"]:
        assert 0.0 <= p["violation_lower"] <= p["violation_upper"] <= 1.0
        est = p["violation_estimate"]
        assert p["violation_lower"] <= est["ci"][0] <= est["value"] <= est["ci"][1] <= p["violation_upper"]
    idx = load_index(tmp_path / "p.shield", load_onnx(model).sha256)
    assert [t.property for t in idx.trees] == ["theta0", "theta1", "theta2"]
    assert [t.forbidden_actions for t in idx.trees] == [(4, 5, 6), (0, 1, 2), (0, 1, 5, 6)]
    report = (tmp_path / "rep" / "report.md").read_text()
    assert "| theta0 |" in report and "SHA-256" in report


def test_errors_get_exit_code_2_and_a_message(tmp_path, benchmarks):
    cp = benchmarks / "cartpole"
    out = run(cp / "cartpole.onnx", "shield/properties/paper_discrete.toml")
    assert out.returncode == 2 and "is for 7 outputs, network 2" in out.stderr
    bad = tmp_path / "x.vnnlib"
    bad.write_text("(declare-const X_0 Real)\n(assert (<= X_0 1.0)")
    out = run(cp / "cartpole.onnx", bad)
    assert out.returncode == 2 and "unclosed" in out.stderr
    out = run(tmp_path / "missing.onnx", cp / "vnnlib/cartpole_case_safe_14.vnnlib")
    assert out.returncode == 2 and "does not exist" in out.stderr and "Traceback" not in out.stderr


def test_recurrent_policy_gets_a_state_invariant(tmp_path):
    from tests.shield.nets import lstm_policy

    model = lstm_policy(tmp_path / "l.onnx", n_in=17, hidden=4, n_out=7, seed=2)
    out = run(model, "shield/properties/paper_discrete.toml", "--json", "--timeout", "2", "--workers", "1")
    assert out.returncode in (0, 1, 3), out.stderr
    obj = json.loads(out.stdout)
    assert obj["recurrent_state"] and "post-fixed point" in obj["recurrent_state"][0]
    assert np.isfinite(obj["violation_upper"])


def test_a_spec_contains_the_union_of_its_boxes():
    from aquashield.shield.spec import Clause, Spec

    spec = Spec("two", ((np.zeros(2), np.ones(2)), (np.array([2.0, 0.0]), np.array([3.0, 1.0]))),
                (Clause(np.eye(2), np.zeros(2)),), 2)
    x = np.array([[0.5, 0.5], [2.5, 1.0], [1.5, 0.5], [0.5, 1.01]])
    np.testing.assert_array_equal(spec.contains(x), [True, True, False, False])
    assert spec.contains(np.array([3.0, 0.0])).tolist() == [True]  # one point, faces included
