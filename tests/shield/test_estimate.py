"""The sampled violation estimate: exact binomial intervals and coverage of a known truth."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from aquashield.shield.bab import Method, verify
from aquashield.shield.estimate import clopper_pearson, estimate_violation
from aquashield.shield.network import load_onnx
from aquashield.shield.spec import Spec, argmax_clauses


@pytest.mark.parametrize(("hits", "n", "low", "high"), [
    (5, 100, 0.016431879, 0.112834911),   # reference values of the exact interval
    (50, 100, 0.398321130, 0.601678870),
    (0, 100, 0.0, 1 - 0.025 ** (1 / 100)),
    (100, 100, 0.025 ** (1 / 100), 1.0),
])
def test_clopper_pearson_matches_reference_values(hits, n, low, high):
    lo, hi = clopper_pearson(hits, n)
    assert lo == pytest.approx(low, abs=1e-8) and hi == pytest.approx(high, abs=1e-8)


def test_clopper_pearson_rejects_impossible_counts():
    with pytest.raises(ValueError, match=r"hits 7 must lie in 0\.\.5"):
        clopper_pearson(7, 5)


def _abs_net(path):
    """y0 = |x0 - 0.5| (two ReLUs), y1 = 0.2: argmax is action 1 exactly where |x0 - 0.5| <= 0.2."""
    w1 = np.array([[1.0, -1.0], [0.0, 0.0]], np.float32)
    b1 = np.array([-0.5, 0.5], np.float32)
    w2 = np.array([[1.0, 0.0], [1.0, 0.0]], np.float32)
    b2 = np.array([0.0, 0.2], np.float32)
    inits = [numpy_helper.from_array(a, n) for a, n in ((w1, "W1"), (b1, "b1"), (w2, "W2"), (b2, "b2"))]
    nodes = [helper.make_node("Gemm", ["x", "W1", "b1"], ["z"]), helper.make_node("Relu", ["z"], ["a"]),
             helper.make_node("Gemm", ["a", "W2", "b2"], ["y"])]
    graph = helper.make_graph(nodes, "abs", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2])], inits)
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]), str(path))
    return path


@pytest.mark.parametrize("depth", [2, 4, 7])
def test_estimate_covers_the_true_violation_and_stays_within_the_proof(tmp_path, depth):
    net = load_onnx(_abs_net(tmp_path / "abs.onnx"))
    spec = Spec("mid", ((np.zeros(2), np.ones(2)),), argmax_clauses([1], 2), 2, (1,))
    res = verify(net, spec, Method.SYMBOLIC, timeout_s=30, max_depth=depth, stop_at_counterexample=False)
    assert res.violation_lower <= 0.4 <= res.violation_upper
    assert res.violation_upper - res.violation_lower > 0  # the depth limit leaves unknown leaves to sample
    est = estimate_violation(net, spec, res, samples=40000, seed=depth)
    assert res.violation_lower <= est.ci_low <= 0.4 <= est.ci_high <= res.violation_upper
    unknown = res.violation_upper - res.violation_lower
    assert est.value == pytest.approx(0.4, abs=0.03 * unknown)  # far tighter than the proof's bracket
    assert est.samples == 40000 and 0 < est.hits < est.samples


def test_nothing_unknown_means_nothing_to_sample(tmp_path):
    net = load_onnx(_abs_net(tmp_path / "abs.onnx"))
    spec = Spec("safe", ((np.array([0.8, 0.0]), np.array([1.0, 1.0])),), argmax_clauses([1], 2), 2, (1,))
    res = verify(net, spec, Method.SYMBOLIC, timeout_s=30, stop_at_counterexample=False)
    est = estimate_violation(net, spec, res, samples=1000)
    assert res.violation_upper == 0.0 and (est.value, est.ci_low, est.ci_high, est.samples) == (0.0, 0.0, 0.0, 0)
