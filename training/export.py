"""ONNX export of trained policies, built node by node from the torch weights.

The contract (what ``runtime/`` and ``shield/`` read):

* input ``obs``: float32 [N, 17], the observation of ``aquashield.core.contract``, raw (PPO's
  normaliser is folded into the first layer);
* recurrent policies: inputs ``h_in``, ``c_in`` float32 [N, 32] and outputs ``h_out``,
  ``c_out`` [N, 32] (one LSTM step; zeros start an episode);
* output ``q`` float32 [N, 7] (value-based; the action is the argmax) or ``motors``
  float32 [N, 2] (left and right motor power in the policy's motor range, [-1, 1] or
  the paper's forward-only [0, 1], recorded in the metadata); always the first output;
* metadata properties ``aquashield.*``: the observation and action contracts, the
  architecture, the algorithm, the seed, the training commit and the episode.

Only operators the verifier reads are used (Gemm, Relu, Sigmoid, Unsqueeze, Squeeze,
LSTM), at opset 13; the dueling head is folded into one Gemm. :func:`check_export`
runs ``onnx.checker`` and compares onnxruntime with the torch model on random inputs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper

from aquashield.core.contract import DISCRETE_MOTOR_TABLE, N_OBS, OBS_HIGH, OBS_LOW
from aquashield.core.files import atomic_path
from aquashield.training.errors import ExportError
from aquashield.training.nets import LSTM_SIZE, PolicyNet, QNet

OPSET = 13


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().double().numpy()


def _lstm_onnx_weights(lstm: torch.nn.LSTM) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """torch gate order (i, f, g, o) -> ONNX (i, o, f, c); W [1, 4H, in], R [1, 4H, H], B [1, 8H]."""
    H = lstm.hidden_size

    def reorder(a: np.ndarray) -> np.ndarray:
        i, f, g, o = (a[k * H:(k + 1) * H] for k in range(4))
        return np.concatenate([i, o, f, g])

    w = reorder(_np(lstm.weight_ih_l0))[None]
    r = reorder(_np(lstm.weight_hh_l0))[None]
    b = np.concatenate([reorder(_np(lstm.bias_ih_l0)), reorder(_np(lstm.bias_hh_l0))])[None]
    return w, r, b


def policy_metadata(net: QNet | PolicyNet, algo: str, seed: int, commit: str, extra: dict | None = None,
                    scales: dict[str, float] | None = None) -> dict[str, str]:
    """``scales``: the observation's normalisers in metres (``lidar_range_m``, ``distance_max_m``)
    of the scenario trained on, which the onboard runtime needs to build the observation."""
    discrete = isinstance(net, QNet)
    meta = {
        "aquashield.observation": json.dumps({
            "size": N_OBS, "layout": "lidar[0..14] left to right / range, target distance / arena diagonal, "
                                     "target bearing / pi (positive to starboard)",
            "low": OBS_LOW.tolist(), "high": OBS_HIGH.tolist(), **(scales or {})}),
        "aquashield.action": json.dumps(
            {"kind": "discrete", "output": "q", "rule": "argmax",
             "motor_table": DISCRETE_MOTOR_TABLE.tolist()} if discrete else
            {"kind": "continuous", "output": "motors", "order": ["left", "right"], "low": net.motor_range[0],
             "high": net.motor_range[1]}),
        "aquashield.architecture": net.body.arch.value,
        "aquashield.recurrent_state": json.dumps({"inputs": ["h_in", "c_in"], "outputs": ["h_out", "c_out"],
                                                  "size": LSTM_SIZE} if net.body.recurrent else None),
        "aquashield.algorithm": algo,
        "aquashield.seed": str(seed),
        "aquashield.commit": commit,
    }
    for k, v in (extra or {}).items():
        meta[f"aquashield.{k}"] = str(v)
    return meta


def export_policy(net: QNet | PolicyNet, path: str | Path, metadata: dict[str, str],
                  obs_norm: tuple[np.ndarray, np.ndarray] | None = None) -> Path:
    """Writes ``net`` as ONNX (atomically); ``obs_norm`` = (mean, std) folds PPO's input normaliser."""
    body = net.body
    inits: list[onnx.TensorProto] = []
    nodes: list[onnx.NodeProto] = []

    def init(name: str, a: np.ndarray, dtype=np.float32) -> str:
        inits.append(numpy_helper.from_array(np.asarray(a, dtype), name))
        return name

    def gemm(x: str, w: np.ndarray, b: np.ndarray, out: str) -> str:
        nodes.append(helper.make_node("Gemm", [x, init(out + "_W", w), init(out + "_b", b)], [out], transB=1))
        return out

    w1, b1 = _np(body.fc1.weight), _np(body.fc1.bias)
    if obs_norm is not None:  # W ((x - m) / s) + b = (W / s) x + (b - W (m / s))
        mean, std = (np.asarray(a, np.float64) for a in obs_norm)
        w1, b1 = w1 / std[None, :], b1 - (w1 / std[None, :]) @ mean
    x = "obs"
    nodes.append(helper.make_node("Relu", [gemm(x, w1, b1, "fc1")], ["fc1_relu"]))
    feat = "fc1_relu"
    f = TensorProto.FLOAT
    inputs = [helper.make_tensor_value_info("obs", f, ["N", N_OBS])]
    extra_outputs = []
    if body.recurrent:
        w, r, b = _lstm_onnx_weights(body.lstm)
        axes = init("axes0", np.array([0]), np.int64)
        nodes += [helper.make_node("Unsqueeze", [feat, axes], ["lstm_x"]),
                  helper.make_node("Unsqueeze", ["h_in", axes], ["lstm_h0"]),
                  helper.make_node("Unsqueeze", ["c_in", axes], ["lstm_c0"]),
                  helper.make_node("LSTM", ["lstm_x", init("lstm_W", w), init("lstm_R", r), init("lstm_B", b), "",
                                            "lstm_h0", "lstm_c0"], ["lstm_y", "lstm_h1", "lstm_c1"],
                                   hidden_size=LSTM_SIZE),
                  helper.make_node("Squeeze", ["lstm_h1", axes], ["h_out"]),
                  helper.make_node("Squeeze", ["lstm_c1", axes], ["c_out"])]
        inputs += [helper.make_tensor_value_info("h_in", f, ["N", LSTM_SIZE]),
                   helper.make_tensor_value_info("c_in", f, ["N", LSTM_SIZE])]
        extra_outputs = [helper.make_tensor_value_info("h_out", f, ["N", LSTM_SIZE]),
                         helper.make_tensor_value_info("c_out", f, ["N", LSTM_SIZE])]
        feat = "h_out"
    nodes.append(helper.make_node("Relu", [gemm(feat, _np(body.fc2.weight), _np(body.fc2.bias), "fc2")],
                                  ["fc2_relu"]))
    if isinstance(net, QNet):
        wq, bq = net.folded_head()
        gemm("fc2_relu", _np(wq), _np(bq), "q")
        outputs = [helper.make_tensor_value_info("q", f, ["N", wq.shape[0]])]
    else:
        low, high = net.motor_range
        unit = "motors" if (low, high) == (0.0, 1.0) else "motors_unit"
        nodes.append(helper.make_node("Sigmoid", [gemm("fc2_relu", _np(net.mean.weight), _np(net.mean.bias),
                                                       "motors_logit")], [unit]))
        if unit != "motors":  # low + (high - low) * sigmoid, as PolicyNet.head
            gemm(unit, (high - low) * np.eye(2, dtype=np.float32), np.full(2, low, np.float32), "motors")
        outputs = [helper.make_tensor_value_info("motors", f, ["N", 2])]
    graph = helper.make_graph(nodes, "aquashield_policy", inputs, outputs + extra_outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="aquashield")
    model.ir_version = 8
    helper.set_model_props(model, metadata)
    onnx.checker.check_model(model, full_check=True)
    path = Path(path)
    with atomic_path(path) as tmp:
        onnx.save(model, str(tmp))
    return path


@torch.no_grad()
def check_export(net: QNet | PolicyNet, path: str | Path, obs_norm: tuple[np.ndarray, np.ndarray] | None = None,
                 n: int = 256, seed: int = 0, atol: float = 1e-4) -> float:
    """onnx.checker plus onnxruntime vs torch on ``n`` random inputs; returns the largest
    difference, relative where an output exceeds 1 in size (float32 rounds large logits, and
    the exported dueling head sums in another order), and raises :class:`ExportError` above
    ``atol``."""
    import onnxruntime as ort

    onnx.checker.check_model(onnx.load(str(path)), full_check=True)
    rng = np.random.default_rng(seed)
    obs = rng.uniform(OBS_LOW, OBS_HIGH, (n, N_OBS)).astype(np.float32)
    feeds = {"obs": obs}
    state = None
    if net.body.recurrent:
        h = rng.uniform(-1, 1, (n, LSTM_SIZE)).astype(np.float32)
        c = rng.uniform(-3, 3, (n, LSTM_SIZE)).astype(np.float32)
        feeds.update(h_in=h, c_in=c)
        state = (torch.as_tensor(h), torch.as_tensor(c))
    x = obs if obs_norm is None else ((obs - obs_norm[0]) / obs_norm[1]).astype(np.float32)
    y, st = net(torch.as_tensor(x), state)
    want = [y.numpy()] + ([st[0].numpy(), st[1].numpy()] if st is not None else [])
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, feeds)
    diff = max(float((np.abs(g - w) / np.maximum(1.0, np.abs(w))).max()) for g, w in zip(got, want, strict=True))
    if not diff <= atol:
        raise ExportError(f"{path}: onnxruntime and torch differ by {diff:.3g} (> {atol:g}, relative above 1) "
                          "on random inputs")
    return diff
