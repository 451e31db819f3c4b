"""ONNX loading: operators, old-IR initializers, LSTM decomposition, refusals."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper

from aquashield.shield.network import NetworkError, load_onnx
from tests.shield.nets import lstm_policy, mlp


def ort_eval(path, feeds: dict) -> list[np.ndarray]:
    s = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return s.run(None, {k: v.astype(np.float32) for k, v in feeds.items()})


@pytest.mark.parametrize(("acts", "old_ir", "gemm"), [
    (["Relu", "Relu"], False, False), (["Tanh", "Sigmoid"], True, False), (["Relu", "Tanh"], False, True)])
def test_dense_networks_match_onnxruntime(tmp_path, acts, old_ir, gemm):
    path = mlp(tmp_path / "m.onnx", [5, 12, 9, 3], acts, old_ir=old_ir, gemm=gemm)
    net = load_onnx(path)
    x = np.random.default_rng(1).uniform(-2, 2, (20, 5))
    ref = np.concatenate([ort_eval(path, {"x": xi[None]})[0] for xi in x])
    assert np.abs(net.evaluate(x) - ref).max() < 1e-5
    assert net.inputs == [("x", 5)] and len(net.sha256) == 64


def test_lstm_step_matches_onnxruntime(tmp_path):
    path = lstm_policy(tmp_path / "l.onnx")
    net = load_onnx(path)
    assert [n for n, _ in net.inputs] == ["obs", "h0", "c0"] and net.input_size == 6 + 4 + 4
    rng = np.random.default_rng(2)
    for _ in range(10):
        obs, h, c = rng.uniform(-1, 1, 6), rng.uniform(-1, 1, 4), rng.uniform(-2, 2, 4)
        q, h1, c1 = ort_eval(path, {"obs": obs[None], "h0": h.reshape(1, 1, 4), "c0": c.reshape(1, 1, 4)})
        vals = net.run(np.concatenate([obs, h, c])[None])
        assert np.abs(vals[net.outputs[0]] - q.ravel()).max() < 1e-5
        assert np.abs(vals[net.outputs[1]] - h1.ravel()).max() < 1e-5
        assert np.abs(vals[net.outputs[2]] - c1.ravel()).max() < 1e-5


def test_unsupported_operators_are_refused_with_name_and_node(tmp_path):
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4])
    g = helper.make_graph([helper.make_node("Softmax", ["x"], ["y"], name="head")], "g", [x], [y])
    path = tmp_path / "s.onnx"
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)]), str(path))
    with pytest.raises(NetworkError, match=r"unsupported operator Softmax at node head"):
        load_onnx(path)


def test_corrupt_and_missing_models_get_a_message(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00not a model")
    with pytest.raises(NetworkError, match="not a readable ONNX model"):
        load_onnx(bad)
    with pytest.raises(NetworkError, match="does not exist"):
        load_onnx(tmp_path / "none.onnx")


def test_public_suites_load_and_match_onnxruntime(benchmarks):
    for rel in ("acasxu/onnx/ACASXU_run2a_1_1_batch_2000.onnx", "cartpole/cartpole.onnx"):
        path = benchmarks / rel
        net = load_onnx(path)  # ACAS Xu: IR 3 with initializers listed in graph.input
        s = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        inp = s.get_inputs()[0]
        x = np.random.default_rng(0).uniform(-0.5, 0.5, (5, net.input_size))
        ref = np.concatenate([s.run(None, {inp.name: xi.astype(np.float32).reshape(inp.shape)})[0] for xi in x])
        assert np.abs(net.evaluate(x) - ref).max() < 1e-5
