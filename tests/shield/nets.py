"""Small ONNX networks built by the tests (no external files)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def _init(name: str, a: np.ndarray):
    return numpy_helper.from_array(np.asarray(a, np.float32), name)


def mlp(path: Path, sizes: list[int], acts: list[str], seed: int = 0, old_ir: bool = False,
        gemm: bool = False) -> Path:
    """A dense network; ``acts[i]`` follows layer i (the last layer is linear)."""
    rng = np.random.default_rng(seed)
    nodes, inits, prev = [], [], "x"
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        w = rng.normal(0, 1.0 / np.sqrt(a), (a, b))
        bias = rng.normal(0, 0.3, b)
        if gemm:
            inits += [_init(f"W{i}", w.T), _init(f"b{i}", bias)]
            nodes.append(helper.make_node("Gemm", [prev, f"W{i}", f"b{i}"], [f"z{i}"], transB=1))
        else:
            inits += [_init(f"W{i}", w), _init(f"b{i}", bias)]
            nodes.append(helper.make_node("MatMul", [prev, f"W{i}"], [f"m{i}"]))
            nodes.append(helper.make_node("Add", [f"m{i}", f"b{i}"], [f"z{i}"]))
        prev = f"z{i}"
        if i < len(acts):
            nodes.append(helper.make_node(acts[i], [prev], [f"a{i}"]))
            prev = f"a{i}"
    nodes.append(helper.make_node("Identity", [prev], ["y"]))
    inputs = [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, sizes[0]])]
    if old_ir:
        inputs += [helper.make_tensor_value_info(t.name, TensorProto.FLOAT, list(t.dims)) for t in inits]
    graph = helper.make_graph(nodes, "mlp", inputs, [helper.make_tensor_value_info("y", TensorProto.FLOAT,
                                                                                   [1, sizes[-1]])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    if old_ir:
        model.ir_version = 3
    onnx.save(model, str(path))
    return path


def lstm_policy(path: Path, n_in: int = 6, hidden: int = 4, n_out: int = 3, seed: int = 0) -> Path:
    """Dense ReLU -> one-step LSTM (state as inputs) -> Dense: the paper's shape, small."""
    rng = np.random.default_rng(seed)
    d = 8
    inits = [
        _init("W0", rng.normal(0, 0.5, (n_in, d))), _init("b0", rng.normal(0, 0.2, d)),
        _init("Wl", rng.normal(0, 0.6, (1, 4 * hidden, d))), _init("Rl", rng.normal(0, 0.6, (1, 4 * hidden, hidden))),
        _init("Bl", rng.normal(0, 0.3, (1, 8 * hidden))),
        _init("W1", rng.normal(0, 0.7, (hidden, n_out))), _init("b1", rng.normal(0, 0.2, n_out)),
        numpy_helper.from_array(np.array([1, 1, d], np.int64), "shape3"),
        numpy_helper.from_array(np.array([1, hidden], np.int64), "shape2"),
    ]
    nodes = [
        helper.make_node("MatMul", ["obs", "W0"], ["m0"]), helper.make_node("Add", ["m0", "b0"], ["z0"]),
        helper.make_node("Relu", ["z0"], ["a0"]), helper.make_node("Reshape", ["a0", "shape3"], ["seq"]),
        helper.make_node("LSTM", ["seq", "Wl", "Rl", "Bl", "", "h0", "c0"], ["Y", "h1", "c1"], hidden_size=hidden),
        helper.make_node("Reshape", ["h1", "shape2"], ["hf"]),
        helper.make_node("MatMul", ["hf", "W1"], ["m1"]), helper.make_node("Add", ["m1", "b1"], ["q"]),
    ]
    f = TensorProto.FLOAT
    graph = helper.make_graph(
        nodes, "lstm_policy",
        [helper.make_tensor_value_info("obs", f, [1, n_in]), helper.make_tensor_value_info("h0", f, [1, 1, hidden]),
         helper.make_tensor_value_info("c0", f, [1, 1, hidden])],
        [helper.make_tensor_value_info("q", f, [1, n_out]), helper.make_tensor_value_info("h1", f, [1, 1, hidden]),
         helper.make_tensor_value_info("c1", f, [1, 1, hidden])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    onnx.save(model, str(path))
    return path
