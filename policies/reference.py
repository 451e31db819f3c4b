"""A hand-written steering controller written as an ONNX policy of the training contract.

It is not learned. It exists so that the runtime, its tests and its benchmark run on a
policy file that behaves sensibly and that the verifier can index, before (and beside)
trained policies. It is a two-layer ReLU network with hand-set weights:

* hidden units: ``relu(bearing)``, ``relu(-bearing)`` and, per lidar ray, the nearness
  ``relu(near - range)`` (normalised ranges, ``near`` = 0.6 of the lidar range);
* a steering demand ``u = gain * bearing + avoid * sum_i w_i * nearness_i``, with
  ``w_i = +(1 + cos angle_i)`` for rays to port (an obstacle to port pushes to starboard),
  ``-(1 + cos angle_i)`` to starboard, so that rays near the bow count double;
* discrete output ``q_a = s_a * u - 0.5 * s_a^2`` for the 7 actions' turn strengths
  ``s = (1, 2/3, 1/3, 0, -1/3, -2/3, -1)`` (Strong Right .. Strong Left): the argmax is
  the action whose strength is nearest to ``u``;
* continuous output ``(left, right) = clip(0.7 +- 0.3 u, 0, 1)`` built from ReLUs.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from aquashield.core.contract import DISCRETE_MOTOR_TABLE, N_OBS, N_RAYS, OBS_BEARING, OBS_HIGH, OBS_LOW, RAY_ANGLES_DEG
from aquashield.core.files import write_atomic

TURN = np.array([1.0, 2 / 3, 1 / 3, 0.0, -1 / 3, -2 / 3, -1.0])


def _hidden(near: float) -> tuple[np.ndarray, np.ndarray]:
    n_h = 2 + N_RAYS
    A = np.zeros((n_h, N_OBS))
    a = np.zeros(n_h)
    A[0, OBS_BEARING], A[1, OBS_BEARING] = 1.0, -1.0
    for i in range(N_RAYS):
        A[2 + i, i] = -1.0
        a[2 + i] = near
    return A, a


def _demand(gain: float, avoid: float) -> np.ndarray:
    w = np.zeros(2 + N_RAYS)
    w[0], w[1] = gain, -gain
    for i, ang in enumerate(RAY_ANGLES_DEG):
        side = 1.0 if ang > 1e-9 else (-1.0 if ang < -1e-9 else 0.5)  # dead ahead: lean to starboard
        w[2 + i] = avoid * side * (1.0 + math.cos(math.radians(ang)))
    return w


def write_reference_policy(path: str | Path, discrete: bool = True, gain: float = 8.0, avoid: float = 6.0,
                           near: float = 0.8, lidar_range_m: float = 10.0, distance_max_m: float = 50 * math.sqrt(2)
                           ) -> Path:
    path = Path(path)
    A, a = _hidden(near)
    u = _demand(gain, avoid)
    f = TensorProto.FLOAT
    inits = [numpy_helper.from_array(A.T.astype(np.float32), "W1"), numpy_helper.from_array(a.astype(np.float32), "b1")]
    nodes = [helper.make_node("Gemm", ["obs", "W1", "b1"], ["z1"]), helper.make_node("Relu", ["z1"], ["h1"])]
    if discrete:
        W2 = np.outer(TURN, u)
        b2 = -0.5 * TURN**2
        inits += [numpy_helper.from_array(W2.T.astype(np.float32), "W2"),
                  numpy_helper.from_array(b2.astype(np.float32), "b2")]
        nodes.append(helper.make_node("Gemm", ["h1", "W2", "b2"], ["q"]))
        out = helper.make_tensor_value_info("q", f, ["N", 7])
        action = {"kind": "discrete", "output": "q", "rule": "argmax", "motor_table": DISCRETE_MOTOR_TABLE.tolist()}
    else:
        # pre = (0.7 + 0.3u, 0.7 - 0.3u); motors = relu(pre) - relu(pre - 1) = clip(pre, 0, 1)
        W2 = np.stack([0.3 * u, -0.3 * u, 0.3 * u, -0.3 * u])
        b2 = np.array([0.7, 0.7, -0.3, -0.3])
        W3 = np.array([[1.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, -1.0]])
        inits += [numpy_helper.from_array(W2.T.astype(np.float32), "W2"),
                  numpy_helper.from_array(b2.astype(np.float32), "b2"),
                  numpy_helper.from_array(W3.T.astype(np.float32), "W3"),
                  numpy_helper.from_array(np.zeros(2, np.float32), "b3")]
        nodes += [helper.make_node("Gemm", ["h1", "W2", "b2"], ["z2"]), helper.make_node("Relu", ["z2"], ["h2"]),
                  helper.make_node("Gemm", ["h2", "W3", "b3"], ["motors"])]
        out = helper.make_tensor_value_info("motors", f, ["N", 2])
        action = {"kind": "continuous", "output": "motors", "order": ["left", "right"], "low": 0.0, "high": 1.0}
    graph = helper.make_graph(nodes, "reference_controller", [helper.make_tensor_value_info("obs", f, ["N", N_OBS])],
                              [out], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)],
                              producer_name="aquashield.reference_policy")
    helper.set_model_props(model, {
        "aquashield.observation": json.dumps({"size": N_OBS, "low": OBS_LOW.tolist(), "high": OBS_HIGH.tolist(),
                                              "lidar_range_m": lidar_range_m, "distance_max_m": distance_max_m}),
        "aquashield.action": json.dumps(action),
        "aquashield.architecture": "mlp",
        "aquashield.recurrent_state": "null",
        "aquashield.algorithm": "reference (hand-written, not learned)",
        "aquashield.seed": "0",
        "aquashield.commit": "n/a"})
    onnx.checker.check_model(model)
    write_atomic(path, model.SerializeToString())
    return path
