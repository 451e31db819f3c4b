"""Marabou (maraboupy), an independent complete verifier, as the oracle: on sub-boxes of the
shipped policies' properties and on instances of the public suites, every box the shield's
verifier proves is unsat for Marabou, and every counterexample it reports is one Marabou
cannot refute."""

from __future__ import annotations

import csv
import warnings

import numpy as np
import pytest

from aquashield.bench.verify import benchmarks_dir
from aquashield.policies import model as policy_model
from aquashield.shield.bab import Method, Outcome, ort_confirmer, verify
from aquashield.shield.network import load_onnx
from aquashield.shield.spec import PROPERTY_DIR, Spec, load_spec, load_vnnlib

Marabou = pytest.importorskip("maraboupy.Marabou", reason="maraboupy (a dev dependency; wheels for CPython 3.11)")


def marabou(model, spec: Spec, timeout_s: float = 60.0) -> str:
    """'sat' if some box and clause of ``spec`` has a point for Marabou, 'unsat' if none, else 'timeout'."""
    answers = []
    for lo, hi in spec.boxes:
        for clause in spec.clauses:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                net = Marabou.read_onnx(str(model))
            x, y = net.inputVars[0].flatten(), net.outputVars[0].flatten()
            for i, v in enumerate(x):
                net.setLowerBound(int(v), float(lo[i]))
                net.setUpperBound(int(v), float(hi[i]))
            for row, d in zip(clause.C, clause.d, strict=True):
                nz = np.flatnonzero(row)
                net.addInequality([int(y[k]) for k in nz], [float(row[k]) for k in nz], float(d))
            code = net.solve(options=Marabou.createOptions(verbosity=0, timeoutInSeconds=int(timeout_s)),
                             verbose=False)[0]
            if code == "sat":
                return "sat"
            answers.append(code)
    return "unsat" if all(a == "unsat" for a in answers) else "timeout"


def _agree(ours: Outcome, theirs: str, where: str) -> None:
    if ours is Outcome.HOLDS:
        assert theirs != "sat", f"{where}: the shield proves it, Marabou finds a counterexample"
    if ours is Outcome.VIOLATED:
        assert theirs != "unsat", f"{where}: the shield reports a counterexample, Marabou proves it safe"


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["discrete", "baselines/rainbow"])
def test_marabou_agrees_on_sub_boxes_of_the_shipped_properties(policy):
    path = policy_model(policy)
    net = load_onnx(path)
    rng = np.random.default_rng(0)
    decided = 0
    for prop in load_spec(PROPERTY_DIR / "paper_discrete.toml", None, 7):
        lo0, hi0 = prop.boxes[0]
        for width in (1 / 8,):
            span = (hi0 - lo0) * width
            lo = lo0 + (hi0 - lo0 - span) * rng.random(lo0.size)
            sub = Spec(prop.name, ((lo, lo + span),), prop.clauses, prop.n_outputs, prop.forbidden_actions)
            res = verify(net, sub, Method.SYMBOLIC, timeout_s=30, workers=1,
                         confirm=ort_confirmer(path, sub, net.inputs))
            if res.outcome is Outcome.UNKNOWN:
                continue
            decided += 1
            _agree(res.outcome, marabou(path, sub), f"{policy} {prop.name} width {width:g}")
    assert decided >= 2


def _suite(name: str):
    root = benchmarks_dir() / name
    if not (root / "instances.csv").is_file():
        pytest.skip(f"the VNN-COMP suites are not under {benchmarks_dir()} (set AQUASHIELD_BENCHMARKS)")
    with open(root / "instances.csv", newline="") as f:
        return root, list(csv.DictReader(f))


@pytest.mark.slow
@pytest.mark.parametrize("suite,picks", [("cartpole", (0, 50, 99)), ("acasxu", (0, 8, 100, 150))])
def test_marabou_agrees_on_suite_instances(suite, picks):
    root, rows = _suite(suite)
    for i in picks:
        r = rows[i]
        net = load_onnx(root / r["onnx"])
        spec = load_vnnlib(root / r["vnnlib"], net.input_size, net.output_size())
        res = verify(net, spec, Method.SYMBOLIC, timeout_s=20, workers=1,
                     confirm=ort_confirmer(root / r["onnx"], spec, net.inputs))
        theirs = marabou(root / r["onnx"], spec, timeout_s=30)
        _agree(res.outcome, theirs, f"{suite} {r['onnx']} {r['vnnlib']}")
        if theirs != "timeout":
            assert theirs == ("sat" if r["expected"] == "violated" else "unsat"), "Marabou against the ground truth"
