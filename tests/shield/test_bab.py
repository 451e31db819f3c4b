"""Branch and bound over sub-boxes: sound decisions, sound leaves, the violation metric."""

from __future__ import annotations

import csv
import os

import numpy as np
import pytest

from aquashield.shield.bab import Label, Method, Outcome, ort_confirmer, verify
from aquashield.shield.network import load_onnx
from aquashield.shield.spec import Clause, Spec, argmax_clauses, load_vnnlib
from tests.shield.nets import mlp


def instances(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_cartpole_suite_is_decided_and_never_contradicts_the_ground_truth(benchmarks):
    rows = instances(benchmarks / "cartpole/instances.csv")
    net = load_onnx(benchmarks / "cartpole" / rows[0]["onnx"])
    decided = 0
    for r in rows:
        spec = load_vnnlib(benchmarks / "cartpole" / r["vnnlib"], net.input_size, net.output_size())
        res = verify(net, spec, Method.SYMBOLIC, timeout_s=10,
                     confirm=ort_confirmer(benchmarks / "cartpole" / r["onnx"], spec, net.inputs))
        got = res.outcome.name.lower()
        assert got in ("unknown", r["expected"]), f"{r['vnnlib']}: expected {r['expected']}, got {got}"
        decided += got != "unknown"
    assert decided == len(rows) == 100


@pytest.mark.slow
@pytest.mark.parametrize("method", [Method.INTERVAL, Method.SYMBOLIC])
def test_acasxu_suite_never_contradicts_the_ground_truth(benchmarks, method):
    budget = float(os.environ.get("AQUASHIELD_ACAS_SECONDS", "1.5"))
    rows = instances(benchmarks / "acasxu/instances.csv")
    wrong, decided = [], 0
    for r in rows:
        net = load_onnx(benchmarks / "acasxu" / r["onnx"])
        spec = load_vnnlib(benchmarks / "acasxu" / r["vnnlib"], net.input_size, net.output_size())
        res = verify(net, spec, method, timeout_s=budget,
                     confirm=ort_confirmer(benchmarks / "acasxu" / r["onnx"], spec, net.inputs))
        got = res.outcome.name.lower()
        decided += got != "unknown"
        if got not in ("unknown", r["expected"]):
            wrong.append((r["onnx"], r["vnnlib"], r["expected"], got))
    assert not wrong, wrong
    assert decided > 0


def splitting_spec(tmp_path, sizes: list[int], acts: list[str], lo, hi):
    """A network and an argmax property that holds on part of the box and fails on the rest."""
    for seed in range(50):
        net = load_onnx(mlp(tmp_path / f"m{seed}.onnx", sizes, acts, seed=seed))
        pts = np.random.default_rng(0).uniform(lo, hi, (4000, len(lo)))
        share = np.bincount(net.evaluate(pts).argmax(axis=1), minlength=sizes[-1]) / len(pts)
        k = int(np.argmin(np.abs(share - 0.4)))
        if 0.15 < share[k] < 0.85:
            return net, Spec(f"argmax{k}", ((lo, hi),), argmax_clauses([k], sizes[-1]), sizes[-1])
    raise AssertionError("no splitting network found")


def test_no_sampled_point_in_a_holds_leaf_violates(tmp_path):
    lo, hi = -np.ones(3), np.ones(3)
    net, spec = splitting_spec(tmp_path, [3, 20, 20, 3], ["Relu", "Tanh"], lo, hi)
    for method in Method:
        res = verify(net, spec, method, timeout_s=20, max_depth=14, stop_at_counterexample=False)
        rng = np.random.default_rng(1)
        holds = [(a, b) for _, a, b, lab in res.tree.leaves() if lab is Label.HOLDS]
        violated = [(a, b) for _, a, b, lab in res.tree.leaves() if lab is Label.VIOLATED]
        assert holds and violated  # the property splits the box
        for a, b in holds:
            pts = a + (b - a) * rng.random((50, 3))
            assert not spec.is_counterexample(net.evaluate(pts)).any()
        for a, b in violated:
            pts = a + (b - a) * rng.random((50, 3))
            assert spec.is_counterexample(net.evaluate(pts)).all()


def test_violation_metric_brackets_the_sampled_violation_rate(tmp_path):
    lo, hi = -np.ones(2), np.ones(2)
    net, spec = splitting_spec(tmp_path, [2, 16, 16, 3], ["Relu", "Relu"], lo, hi)
    res = verify(net, spec, Method.SYMBOLIC, timeout_s=30, max_depth=16, stop_at_counterexample=False)
    pts = np.random.default_rng(0).uniform(-1, 1, (200_000, 2))
    rate = spec.is_counterexample(net.evaluate(pts)).mean()
    assert res.violation_lower <= rate + 0.005 and rate - 0.005 <= res.violation_upper
    assert res.violation_lower > 0.0 and res.violation_upper < 1.0
    assert res.violation_upper - res.violation_lower < 0.05  # decided almost everywhere


def test_degenerate_dimensions_do_not_zero_the_volume(tmp_path):
    net = load_onnx(mlp(tmp_path / "m.onnx", [3, 8, 2], ["Relu"], seed=3))
    lo, hi = np.array([-1.0, 0.3, -1.0]), np.array([1.0, 0.3, 1.0])  # x1 is a fixed value
    spec = Spec("y0>=y1", ((lo, hi),), (Clause(np.array([[-1.0, 1.0]]), np.array([0.0])),), 2)
    res = verify(net, spec, Method.SYMBOLIC, timeout_s=20, max_depth=14, stop_at_counterexample=False)
    pts = np.random.default_rng(0).uniform(lo, hi, (100_000, 3))
    rate = spec.is_counterexample(net.evaluate(pts)).mean()
    assert res.violation_lower - 0.01 <= rate <= res.violation_upper + 0.01


def test_counterexamples_are_real_and_inside_the_box(tmp_path):
    path = mlp(tmp_path / "m.onnx", [4, 10, 10, 2], ["Relu", "Relu"], seed=8)
    net = load_onnx(path)
    lo, hi = -np.ones(4), np.ones(4)
    for clause in (Clause(np.array([[1.0, -1.0]]), np.array([0.0])), Clause(np.array([[-1.0, 1.0]]), np.array([0.0]))):
        spec = Spec("c", ((lo, hi),), (clause,), 2)
        res = verify(net, spec, Method.SYMBOLIC, timeout_s=10, confirm=ort_confirmer(path, spec, net.inputs))
        if res.outcome is Outcome.VIOLATED:
            x = np.array(res.counterexample)
            assert (lo <= x).all() and (x <= hi).all()
            assert spec.is_counterexample(net.evaluate(x[None]))[0]


def test_workers_give_the_same_result(tmp_path):
    net, spec = splitting_spec(tmp_path, [3, 12, 12, 3], ["Relu", "Relu"], -np.ones(3), np.ones(3))
    one = verify(net, spec, Method.SYMBOLIC, timeout_s=60, max_depth=10, stop_at_counterexample=False, workers=1)
    two = verify(net, spec, Method.SYMBOLIC, timeout_s=60, max_depth=10, stop_at_counterexample=False, workers=2)
    assert one.boxes == two.boxes
    assert one.violation_lower == pytest.approx(two.violation_lower)
    assert one.violation_upper == pytest.approx(two.violation_upper)
