"""A network as the verifier sees it: operations on flat float64 vectors.

:func:`load_onnx` turns an ONNX graph into a :class:`Network`: a topologically ordered
list of a few primitive operators on flat vectors (row-major element order, batch
dimension 1), the classes of :mod:`aquashield.shield.ops`, which hold every rule of an
operator (evaluation and bounds). Shape-only operators (Flatten, Reshape, Squeeze,
Unsqueeze, Identity) become aliases; Gemm, MatMul, Add, Sub and Mul by constants become
:class:`Affine`; Relu, Sigmoid and Tanh become their :class:`Activation` classes; one-step
LSTMs are decomposed into affine maps, sigmoid/tanh, slices and elementwise products. Any
other operator is refused with its name and node.

Weights are converted from the model's float32 to float64 exactly; all verification
arithmetic is float64.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aquashield.shield.ops import Activation, Affine, Op, Product, Sigmoid, Slice, Tanh, operator_classes


class NetworkError(ValueError):
    """The ONNX model cannot be verified as it is; the message names the node and the fix."""


@dataclass
class Network:
    """Graph inputs (name, size), ordered operations and graph outputs.

    The verification domain is the concatenation of all inputs, in order.
    """

    inputs: list[tuple[str, int]]
    ops: list[Op]
    outputs: list[str]
    sizes: dict[str, int] = field(default_factory=dict)
    sha256: str = ""
    """SHA-256 of the ONNX file the network came from."""
    recurrent: list[tuple[str, str]] = field(default_factory=list)
    """(state input, next-state value) pairs of recurrent cells (LSTM initial_h -> Y_h, ...)."""

    @property
    def input_size(self) -> int:
        return sum(n for _, n in self.inputs)

    def output_size(self, name: str | None = None) -> int:
        return self.sizes[name or self.outputs[0]]

    def evaluate(self, x: np.ndarray, output: str | None = None) -> np.ndarray:
        """Outputs for a batch of concatenated inputs ``x`` (B, input_size), in float64."""
        vals = self.run(np.atleast_2d(np.asarray(x, np.float64)))
        return vals[output or self.outputs[0]]

    def run(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """Every value (B, size) for a batch of concatenated inputs ``x`` (B, input_size)."""
        vals: dict[str, np.ndarray] = {}
        start = 0
        for name, n in self.inputs:
            vals[name] = x[:, start:start + n]
            start += n
        for op in self.ops:
            vals[op.output] = op.evaluate([vals[name] for name in op.inputs])
        return vals

    def with_output_map(self, c: np.ndarray, d: np.ndarray, output: str | None = None) -> Network:
        """A copy whose only output is ``c @ y - d`` (specification functions appended)."""
        name = output or self.outputs[0]
        spec = Affine("__spec__", (name,), (np.asarray(c, np.float64),), -np.asarray(d, np.float64))
        sizes = dict(self.sizes)
        sizes["__spec__"] = spec.size
        return Network(self.inputs, [*self.ops, spec], ["__spec__"], sizes, self.sha256, self.recurrent)


# ------------------------------------------------------------------ ONNX loading
ACTIVATIONS: dict[str, type[Activation]] = {cls.onnx_op: cls for cls in operator_classes(Activation)}
"""Elementwise ONNX operators by op_type: every concrete :class:`Activation` class."""
SUPPORTED = ("Gemm", "MatMul", "Add", "Sub", "Mul", *ACTIVATIONS, "Flatten", "Reshape",
             "Squeeze", "Unsqueeze", "Constant", "Identity", "LSTM")


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class _Builder:
    def __init__(self, graph) -> None:
        from onnx import numpy_helper

        self.consts: dict[str, np.ndarray] = {
            t.name: numpy_helper.to_array(t).astype(np.float64) if numpy_helper.to_array(t).dtype.kind == "f"
            else numpy_helper.to_array(t) for t in graph.initializer}
        self.alias: dict[str, str] = {}
        self.sizes: dict[str, int] = {}
        self.ops: list[Op] = []
        self.recurrent: list[tuple[str, str]] = []
        self.counter = 0
        self.uses: dict[str, int] = {}  # how many nodes (and graph outputs) read each tensor
        for node in graph.node:
            for name in node.input:
                self.uses[name] = self.uses.get(name, 0) + 1
        for out in graph.output:
            self.uses[out.name] = self.uses.get(out.name, 0) + 1

    def var(self, name: str) -> str | None:
        """The variable a tensor name refers to, or None for a constant."""
        while name in self.alias:
            name = self.alias[name]
        return None if name in self.consts else name

    def fresh(self, stem: str) -> str:
        self.counter += 1
        return f"{stem}#{self.counter}"

    def emit(self, op: Op) -> str:
        self.ops.append(op)
        self.sizes[op.output] = op.size
        return op.output

    def affine(self, out: str, var: str, w: np.ndarray, b: np.ndarray) -> None:
        w = np.ascontiguousarray(w, np.float64)
        b = np.asarray(b, np.float64).ravel()
        prev = self.ops[-1] if self.ops else None
        if (isinstance(prev, Affine) and prev.output == var and self.uses.get(var, 0) == 1
                and len(prev.inputs) == 1 and not prev.bias.any()
                and w.shape[0] == w.shape[1] and np.array_equal(w, np.eye(w.shape[0]))):
            # x -> W x, then + b (MatMul followed by Add): one affine map W x + b. Exact: the
            # previous bias is zero, so the bias is b itself.
            self.ops[-1] = Affine(out, prev.inputs, prev.weights, b)
            self.alias[var] = out
            self.sizes[out] = prev.size
            return
        self.emit(Affine(out, (var,), (w,), b))


def _attrs(node) -> dict:
    from onnx import helper

    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def _where(node) -> str:
    return f"node {node.name or '(unnamed)'} ({node.op_type}, outputs {list(node.output)})"


def load_onnx(path: str | Path) -> Network:
    """Loads an ONNX model for verification (see the module docstring)."""
    import onnx

    path = Path(path)
    try:
        model = onnx.load(str(path))
    except FileNotFoundError:
        raise NetworkError(f"model {path} does not exist") from None
    except Exception as e:  # onnx raises DecodeError and others for corrupt files
        raise NetworkError(f"{path} is not a readable ONNX model ({e}); re-export it") from None
    g = model.graph
    b = _Builder(g)
    inputs = []
    for inp in g.input:
        if inp.name in b.consts:
            continue  # old IR: initializers are listed among the inputs
        dims = [d.dim_value for d in inp.type.tensor_type.shape.dim]
        if any(d <= 0 for d in dims[1:]):
            raise NetworkError(f"input {inp.name} has symbolic or empty dimensions {dims}; export with fixed sizes")
        n = int(np.prod([max(d, 1) for d in dims]))  # a symbolic batch dimension counts as 1
        inputs.append((inp.name, n))
        b.sizes[inp.name] = n
    for node in g.node:
        _convert(b, node)
    outputs = []
    for out in g.output:
        v = b.var(out.name)
        if v is None:
            raise NetworkError(f"graph output {out.name} is a constant; nothing to verify")
        outputs.append(v)
    return Network(inputs, b.ops, outputs, b.sizes, file_sha256(path), b.recurrent)


def _convert(b: _Builder, node) -> None:
    op = node.op_type
    ins, outs = list(node.input), list(node.output)
    attrs = _attrs(node)
    if op not in SUPPORTED:
        raise NetworkError(f"unsupported operator {op} at {_where(node)}; supported: {', '.join(SUPPORTED)}")
    if op == "Constant":
        from onnx import numpy_helper

        if "value" not in attrs:
            raise NetworkError(f"{_where(node)}: only Constant with a tensor 'value' is supported")
        b.consts[outs[0]] = numpy_helper.to_array(attrs["value"]).astype(np.float64)
        return
    if op in ("Flatten", "Reshape", "Squeeze", "Unsqueeze", "Identity"):
        src = b.var(ins[0])
        if src is None:
            b.consts[outs[0]] = b.consts[_resolve(b, ins[0])]
            return
        b.alias[outs[0]] = src
        return
    if op in ACTIVATIONS:
        src = _need_var(b, ins[0], node)
        b.emit(ACTIVATIONS[op](outs[0], src, b.sizes[src]))
        return
    if op in ("MatMul", "Gemm"):
        x = _need_var(b, ins[0], node)
        w = _const(b, ins[1], node)
        if op == "Gemm":
            if attrs.get("transA", 0):
                raise NetworkError(f"{_where(node)}: Gemm with transA=1 on a variable is not supported")
            w = w.T if attrs.get("transB", 0) else w
            w = w * float(attrs.get("alpha", 1.0))
            bias = _const(b, ins[2], node) * float(attrs.get("beta", 1.0)) if len(ins) > 2 and ins[2] else 0.0
        else:
            bias = 0.0
        if w.ndim != 2 or w.shape[0] != b.sizes[x]:
            raise NetworkError(f"{_where(node)}: weight shape {w.shape} does not fit an input of {b.sizes[x]}")
        b.affine(outs[0], x, w.T, np.broadcast_to(bias, (w.shape[1],)))
        return
    if op in ("Add", "Sub", "Mul"):
        va, vb = b.var(ins[0]), b.var(ins[1])
        if va is not None and vb is not None:
            if op == "Mul":
                b.emit(Product(outs[0], va, vb, b.sizes[va]))
                return
            n = b.sizes[va]
            sign = 1.0 if op == "Add" else -1.0
            b.emit(Affine(outs[0], (va, vb), (np.eye(n), sign * np.eye(n)), np.zeros(n)))
            return
        if va is None and vb is None:
            raise NetworkError(f"{_where(node)}: operation on two constants; fold it before export")
        var = va if va is not None else vb
        const = _const(b, ins[1] if va is not None else ins[0], node)
        n = b.sizes[var]
        c = np.broadcast_to(const.ravel() if const.size == n else const, (n,)) if const.size in (1, n) else None
        if c is None:
            raise NetworkError(f"{_where(node)}: constant of shape {const.shape} does not broadcast to {n} elements")
        if op == "Mul":
            b.affine(outs[0], var, np.diag(c), np.zeros(n))
        elif op == "Add":
            b.affine(outs[0], var, np.eye(n), c)
        elif va is not None:  # x - c
            b.affine(outs[0], var, np.eye(n), -c)
        else:  # c - x
            b.affine(outs[0], var, -np.eye(n), c)
        return
    if op == "LSTM":
        _lstm(b, node, ins, outs, attrs)
        return
    raise NetworkError(f"unsupported operator {op} at {_where(node)}")  # pragma: no cover


def _resolve(b: _Builder, name: str) -> str:
    while name in b.alias:
        name = b.alias[name]
    return name


def _need_var(b: _Builder, name: str, node) -> str:
    v = b.var(name)
    if v is None:
        raise NetworkError(f"{_where(node)}: input {name} is a constant; fold constant subgraphs before export")
    return v


def _const(b: _Builder, name: str, node) -> np.ndarray:
    key = _resolve(b, name)
    if key not in b.consts:
        raise NetworkError(f"{_where(node)}: input {name} must be a constant (weights), but it is a variable")
    return np.asarray(b.consts[key], np.float64)


def _lstm(b: _Builder, node, ins: Sequence[str], outs: Sequence[str], attrs: dict) -> None:
    """One-step, forward, batch-1 ONNX LSTM (gate order i, o, f, c), decomposed."""
    hidden = int(attrs.get("hidden_size", 0))
    direction = attrs.get("direction", b"forward")
    direction = direction.decode() if isinstance(direction, bytes) else direction
    if direction != "forward":
        raise NetworkError(f"{_where(node)}: LSTM direction {direction!r}; only 'forward' is supported")
    acts = [a.decode() if isinstance(a, bytes) else a for a in attrs.get("activations", [])]
    if acts and [a.lower() for a in acts] != ["sigmoid", "tanh", "tanh"]:
        raise NetworkError(f"{_where(node)}: LSTM activations {acts}; only the default Sigmoid, Tanh, Tanh")
    if attrs.get("input_forget", 0) or (len(ins) > 7 and ins[7]) or "clip" in attrs:
        raise NetworkError(f"{_where(node)}: LSTM peepholes, clip and input_forget are not supported")
    x = _need_var(b, ins[0], node)
    w = _const(b, ins[1], node)[0]  # (4H, I)
    r = _const(b, ins[2], node)[0]  # (4H, H)
    hidden = hidden or r.shape[1]
    bias = _const(b, ins[3], node)[0] if len(ins) > 3 and ins[3] else np.zeros(8 * hidden)
    if w.shape[1] != b.sizes[x]:
        raise NetworkError(f"{_where(node)}: LSTM input size {w.shape[1]} but X has {b.sizes[x]} elements "
                           "(only sequence length 1, batch 1 is supported)")
    h0 = b.var(ins[5]) if len(ins) > 5 and ins[5] else None
    c0 = b.var(ins[6]) if len(ins) > 6 and ins[6] else None
    if h0 is None or c0 is None:
        raise NetworkError(f"{_where(node)}: LSTM initial_h and initial_c must be graph inputs "
                           "(the recurrent state is part of the verified domain)")
    gates = b.emit(Affine(b.fresh("lstm.gates"), (x, h0), (w, r), bias[:4 * hidden] + bias[4 * hidden:]))
    parts = {}
    for k, gate in enumerate("iofc"):
        s = b.emit(Slice(b.fresh(f"lstm.{gate}"), gates, k * hidden, (k + 1) * hidden))
        act = Tanh if gate == "c" else Sigmoid
        parts[gate] = b.emit(act(b.fresh(f"lstm.{gate}act"), s, hidden))
    fc = b.emit(Product(b.fresh("lstm.fc"), parts["f"], c0, hidden))
    ig = b.emit(Product(b.fresh("lstm.ig"), parts["i"], parts["c"], hidden))
    c1 = b.emit(Affine(outs[2] if len(outs) > 2 and outs[2] else b.fresh("lstm.c"), (fc, ig),
                       (np.eye(hidden), np.eye(hidden)), np.zeros(hidden)))
    tc = b.emit(Tanh(b.fresh("lstm.tanhc"), c1, hidden))
    h1 = b.emit(Product(outs[1] if len(outs) > 1 and outs[1] else b.fresh("lstm.h"), parts["o"], tc, hidden))
    if outs and outs[0]:
        b.alias[outs[0]] = h1  # Y = the single step's hidden state
    b.recurrent += [(h0, h1), (c0, c1)]
