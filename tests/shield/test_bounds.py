"""Every bound method is sound: sampled outputs lie inside the computed bounds."""

from __future__ import annotations

import numpy as np
import pytest

from aquashield.shield.bounds import backsub_values, interval_values, symbolic_values
from aquashield.shield.network import load_onnx
from tests.shield.nets import lstm_policy, mlp


def all_bounds(method: str, net, lo, hi) -> dict:
    if method == "interval":
        return interval_values(net, lo, hi)
    if method == "symbolic":
        out: dict = {}
        symbolic_values(net, lo, hi, bounds_out=out)
        return out
    return backsub_values(net, lo, hi)


def random_boxes(rng, n_boxes: int, dim: int, scale: float):
    c = rng.uniform(-scale, scale, (n_boxes, dim))
    w = rng.uniform(0, scale, (n_boxes, dim)) * (rng.random((n_boxes, dim)) < 0.8)  # some zero widths
    return c - w, c + w


def check_sound(net, lo, hi, method: str, rng, per_box: int = 300) -> float:
    bounds = all_bounds(method, net, lo, hi)
    B, n = lo.shape
    pts = lo[:, None, :] + (hi - lo)[:, None, :] * rng.random((B, per_box, n))
    pts[:, 0], pts[:, 1] = lo, hi  # corners too
    vals = net.run(pts.reshape(-1, n))
    width = 0.0
    for name, (l, u) in bounds.items():
        if name not in vals:
            continue
        v = vals[name].reshape(B, per_box, -1)
        assert (v >= l[:, None, :]).all(), f"{method}: value {name} below its lower bound"
        assert (v <= u[:, None, :]).all(), f"{method}: value {name} above its upper bound"
    for name in net.outputs:
        l, u = bounds[name]
        width += float((u - l).mean())
    return width


METHODS = ["interval", "symbolic", "backsub"]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("acts", [["Relu", "Relu", "Relu"], ["Tanh", "Sigmoid", "Relu"], ["Sigmoid", "Tanh", "Tanh"]])
def test_dense_bounds_are_sound(tmp_path, method, acts):
    rng = np.random.default_rng(hash((method, *acts)) % 2**32)
    for seed in range(3):
        net = load_onnx(mlp(tmp_path / f"m{seed}.onnx", [6, 16, 16, 8, 4], acts, seed=seed))
        for scale in (0.05, 0.5, 3.0):
            lo, hi = random_boxes(rng, 24, 6, scale)
            check_sound(net, lo, hi, method, rng)


@pytest.mark.parametrize("method", METHODS)
def test_lstm_step_bounds_are_sound(tmp_path, method):
    rng = np.random.default_rng(7)
    for seed in range(3):
        net = load_onnx(lstm_policy(tmp_path / f"l{seed}.onnx", seed=seed))
        for scale in (0.05, 0.4, 1.5):
            lo, hi = random_boxes(rng, 16, net.input_size, scale)
            check_sound(net, lo, hi, method, rng)


def test_relaxations_get_tighter_from_interval_to_symbolic_to_backsub(tmp_path):
    rng = np.random.default_rng(3)
    net = load_onnx(mlp(tmp_path / "m.onnx", [5, 30, 30, 30, 4], ["Relu"] * 3, seed=4))
    lo, hi = random_boxes(rng, 32, 5, 0.3)
    w = [check_sound(net, lo, hi, m, rng) for m in METHODS]
    assert w[0] > w[1] > w[2]


def test_public_network_bounds_are_sound(benchmarks):
    rng = np.random.default_rng(0)
    net = load_onnx(benchmarks / "acasxu/onnx/ACASXU_run2a_2_3_batch_2000.onnx")
    lo, hi = random_boxes(rng, 16, 5, 0.1)
    for m in METHODS:
        check_sound(net, lo, hi, m, rng, per_box=200)


def test_degenerate_boxes_give_point_bounds(tmp_path):
    net = load_onnx(mlp(tmp_path / "m.onnx", [4, 8, 3], ["Tanh"], seed=1))
    x = np.random.default_rng(0).uniform(-1, 1, (5, 4))
    y = net.evaluate(x)
    for m in METHODS:
        l, u = all_bounds(m, net, x, x)[net.outputs[0]]
        assert (l <= y).all() and (y <= u).all() and (u - l).max() < 1e-9


def test_bad_boxes_are_refused(tmp_path):
    net = load_onnx(mlp(tmp_path / "m.onnx", [4, 8, 3], ["Relu"]))
    with pytest.raises(ValueError, match="lo <= hi"):
        interval_values(net, np.ones((1, 4)), np.zeros((1, 4)))
    with pytest.raises(ValueError, match=r"expected \(B, 4\)"):
        interval_values(net, np.zeros((1, 3)), np.ones((1, 3)))
