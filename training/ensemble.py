"""An ensemble of feed-forward policies as one feed-forward ONNX policy.

Members that share one layer structure (Gemm layers with elementwise activations between
them, as :mod:`aquashield.training.export` writes the feed-forward networks) become one wider network
of the same operators whose output is the mean of theirs: the first Gemm stacks the members'
rows (they read the same observation), each inner Gemm is block-diagonal (member i reads
only its own units), and the last Gemm concatenates the members' output maps, divided by
their number, with the mean of their biases. For a value-based policy that is the mean of
the Q-values, whose argmax is the ensemble's action; for a continuous one the mean of the
motor commands. The result is an ordinary model of the ONNX contract (the verifier, the
shield and the runtime take it as they take any feed-forward policy); its metadata is the
first member's, with ``aquashield.ensemble`` listing every member. Recurrent members are
refused: their states cannot be averaged into one state of the contract's size.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
from google.protobuf.message import DecodeError
from onnx import helper, numpy_helper

from aquashield.core.files import relative

CONTRACT_KEYS = ("aquashield.observation", "aquashield.action", "aquashield.architecture",
                 "aquashield.recurrent_state")
"""Metadata every member must share: the ensemble keeps one contract."""
ACTIVATIONS = ("Relu", "Sigmoid", "Tanh")


class EnsembleError(ValueError):
    """The members cannot form one ensemble; the message names the member and the fix."""


def _layers(path: Path) -> tuple[onnx.ModelProto, list[tuple]]:
    """The model and its chain: ("Gemm", W (out, in), b) or (activation,) per node."""
    try:
        model = onnx.load(str(path))
    except (OSError, ValueError, DecodeError, onnx.checker.ValidationError) as e:
        raise EnsembleError(f"{path} is not a readable ONNX model ({e})") from None
    g = model.graph
    if [i.name for i in g.input if i.name not in {t.name for t in g.initializer}] != ["obs"]:
        raise EnsembleError(f"{path} has inputs {[i.name for i in g.input]}; only feed-forward policies (one "
                            "input 'obs') form an ensemble, train the members with --arch mlp")
    weights = {t.name: numpy_helper.to_array(t) for t in g.initializer}
    chain, x = [], "obs"
    for node in g.node:
        if not node.input or node.input[0] != x:
            raise EnsembleError(f"{path}: node {node.name or node.op_type} does not continue a single chain")
        if node.op_type == "Gemm":
            at = {a.name: helper.get_attribute_value(a) for a in node.attribute}
            if at.get("transA", 0) or at.get("alpha", 1.0) != 1.0 or at.get("beta", 1.0) != 1.0 or len(node.input) != 3:
                raise EnsembleError(f"{path}: Gemm {node.name} has attributes {at}; expected y = x W^T + b")
            if node.input[1] not in weights or node.input[2] not in weights:
                raise EnsembleError(f"{path}: Gemm {node.name} takes its weights from another node; expected "
                                    "constant weights")
            w = weights[node.input[1]].astype(np.float64)
            chain.append(("Gemm", w if at.get("transB", 0) else w.T, weights[node.input[2]].astype(np.float64)))
        elif node.op_type in ACTIVATIONS:
            chain.append((node.op_type,))
        else:
            raise EnsembleError(f"{path}: operator {node.op_type} is not a Gemm or an elementwise activation "
                                f"({', '.join(ACTIVATIONS)}); only feed-forward policies form an ensemble")
        x = node.output[0]
    if len(g.output) != 1 or x != g.output[0].name:
        raise EnsembleError(f"{path}: the chain ends in {x!r}, the model's outputs are "
                            f"{[o.name for o in g.output]}; expected one output at the end of the chain")
    if sum(op[0] == "Gemm" for op in chain) < 2 or chain[-1][0] != "Gemm":
        raise EnsembleError(f"{path}: layers {[op[0] for op in chain]}; an ensemble needs a hidden layer and an "
                            "affine last layer (the mean of the members' outputs is taken there)")
    return model, chain


def average_models(paths: list[Path]) -> onnx.ModelProto:
    """One feed-forward model whose output is the mean of the members' outputs."""
    if len(paths) < 2:
        raise EnsembleError(f"an ensemble needs at least 2 members, got {len(paths)}")
    members = [_layers(Path(p)) for p in paths]
    metas = [{q.key: q.value for q in m.metadata_props} for m, _ in members]
    shapes = [[(op[0], op[1].shape) if op[0] == "Gemm" else op for op in chain] for _, chain in members]
    first, chain0 = members[0]
    meta0, shape0 = metas[0], shapes[0]
    for path, meta, shape in zip(paths[1:], metas[1:], shapes[1:], strict=True):
        if shape != shape0:
            raise EnsembleError(f"{path} has layers {shape}, {paths[0]} has {shape0}; members must share one "
                                "network structure")
        differ = [k for k in CONTRACT_KEYS if meta.get(k) != meta0.get(k)]
        if differ:
            raise EnsembleError(f"{path} differs from {paths[0]} in {', '.join(differ)}; members must share the "
                                "observation and action contract")
    gemms = [i for i, op in enumerate(chain0) if op[0] == "Gemm"]
    n, out_name = len(members), first.graph.output[0].name
    nodes, inits, x = [], [], "obs"
    for i, op in enumerate(chain0):
        y = out_name if i == len(chain0) - 1 else f"ensemble_{i}"
        if op[0] != "Gemm":
            nodes.append(helper.make_node(op[0], [x], [y], name=f"ensemble_{op[0].lower()}_{i}"))
            x = y
            continue
        ws, bs = [m[1][i][1] for m in members], [m[1][i][2] for m in members]
        if i == gemms[-1]:  # the members' outputs, averaged
            w, b = np.hstack(ws) / n, np.mean(bs, axis=0)
        elif i == gemms[0]:  # every member reads the observation
            w, b = np.vstack(ws), np.concatenate(bs)
        else:  # member k reads only its own units
            r, c = ws[0].shape
            w = np.zeros((n * r, n * c))
            for k, wk in enumerate(ws):
                w[k * r:(k + 1) * r, k * c:(k + 1) * c] = wk
            b = np.concatenate(bs)
        inits += [numpy_helper.from_array(w.astype(np.float32), f"ensemble_{i}_W"),
                  numpy_helper.from_array(b.astype(np.float32), f"ensemble_{i}_b")]
        nodes.append(helper.make_node("Gemm", [x, f"ensemble_{i}_W", f"ensemble_{i}_b"], [y], transB=1,
                                      name=f"ensemble_gemm_{i}"))
        x = y
    graph = helper.make_graph(nodes, "aquashield_ensemble", list(first.graph.input), list(first.graph.output), inits)
    model = helper.make_model(graph, opset_imports=list(first.opset_import))
    model.ir_version = first.ir_version
    listing = [{"model": relative(p), "sha256": hashlib.sha256(Path(p).read_bytes()).hexdigest(),
                **{k.removeprefix("aquashield."): v for k, v in meta.items()
                   if k in ("aquashield.algorithm", "aquashield.seed", "aquashield.episode", "aquashield.commit",
                            "aquashield.success_rate")}}
               for p, meta in zip(paths, metas, strict=True)]
    helper.set_model_props(model, meta0 | {"aquashield.ensemble": json.dumps(listing)})
    onnx.checker.check_model(model)
    return model
