"""Violation figures of the paper's three properties on trained-looking networks.

The networks are fitted to a hand-written rule controller
that behaves as the properties ask (:func:`rule_action`): observations come from runs of
the dynamic-window baseline in the training scenario plus observations drawn from the
properties' input boxes, all labelled by the rule controller.
The discrete network (17-64-64-7 ReLU) is fitted to its action choices (logits as
Q-values); the continuous one (17-64-64-2 ReLU, sigmoid outputs) to its motor powers
clipped to [0, 1]. Both are written as ONNX and verified with shield/properties/*.toml.

    python experiments/paper_properties.py [--timeout 60] [--out bench_output]
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from aquashield.core.contract import DISCRETE_MOTOR_TABLE
from aquashield.shield.bab import Method
from aquashield.shield.spec import load_decision_properties
from aquashield.shield.verify import VerifyConfig, run_verify
from aquashield.sim_fmu.baseline import DwaController
from aquashield.sim_fmu.env import AquaticNavEnv
from aquashield.sim_fmu.scenario import load_scenario

PROPS = Path(__file__).resolve().parents[1] / "shield" / "properties"


def rule_action(obs: np.ndarray) -> int:
    """Turn away from a near side, go straight between two, else steer to the target."""
    left, front, right = obs[0:5].min() < 0.24, obs[5:10].min() < 0.35, obs[10:15].min() < 0.24
    if left and right:
        return 3
    if left:
        return 0 if front else 1
    if right:
        return 6 if front else 5
    if front:
        return 0 if obs[0:5].mean() < obs[10:15].mean() else 6
    bearing = obs[16]
    for i, lim in enumerate((0.5, 0.2, 0.05)):
        if bearing > lim:
            return i
        if bearing < -lim:
            return 6 - i
    return 3


def collect(n_env_steps: int, n_box: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    sc = load_scenario("training")
    ctl = DwaController(sc.sensors.lidar_range_m, sc.distance_normaliser_m)
    env = AquaticNavEnv(sc)
    obs_list = []
    try:
        obs, _ = env.reset(seed=seed)
        for _ in range(n_env_steps):
            obs_list.append(obs)
            obs, _, term, trunc, _ = env.step(ctl(obs))
            if term or trunc:
                obs, _ = env.reset()
    finally:
        env.close()
    rng = np.random.default_rng(seed)
    for spec in load_decision_properties(PROPS / "paper_discrete.toml"):
        lo, hi = spec.boxes[0]
        obs_list += list(rng.uniform(lo, hi, (n_box, lo.size)).astype(np.float32))
    x = np.asarray(obs_list, np.float64)
    y = np.array([rule_action(o) for o in x])
    return x, y


class Mlp:
    """17-64-64-k ReLU network trained with Adam (NumPy)."""

    def __init__(self, sizes: list[int], seed: int):
        rng = np.random.default_rng(seed)
        self.params = []
        for a, b in itertools.pairwise(sizes):
            self.params += [rng.normal(0, np.sqrt(2.0 / a), (a, b)), np.zeros(b)]

    def forward(self, x: np.ndarray) -> tuple[np.ndarray, list]:
        acts = [x]
        h = x
        n = len(self.params) // 2
        for i in range(n):
            h = h @ self.params[2 * i] + self.params[2 * i + 1]
            if i < n - 1:
                h = np.maximum(h, 0.0)
            acts.append(h)
        return h, acts

    def fit(self, x, target, loss: str, steps: int = 3000, lr: float = 3e-3, seed: int = 0) -> float:
        rng = np.random.default_rng(seed)
        m = [np.zeros_like(p) for p in self.params]
        v = [np.zeros_like(p) for p in self.params]
        n = len(self.params) // 2
        for t in range(1, steps + 1):
            idx = rng.integers(0, len(x), 256)
            out, acts = self.forward(x[idx])
            if loss == "ce":
                p = np.exp(out - out.max(1, keepdims=True))
                p /= p.sum(1, keepdims=True)
                grad = p
                grad[np.arange(len(idx)), target[idx]] -= 1.0
            else:  # mse on sigmoid outputs
                s = 1 / (1 + np.exp(-out))
                grad = 2 * (s - target[idx]) * s * (1 - s)
            grad /= len(idx)
            grads = [None] * len(self.params)
            for i in range(n - 1, -1, -1):
                grads[2 * i] = acts[i].T @ grad
                grads[2 * i + 1] = grad.sum(0)
                if i > 0:
                    grad = (grad @ self.params[2 * i].T) * (acts[i] > 0)
            for k, g in enumerate(grads):
                m[k] = 0.9 * m[k] + 0.1 * g
                v[k] = 0.999 * v[k] + 0.001 * g * g
                self.params[k] -= lr * (m[k] / (1 - 0.9**t)) / (np.sqrt(v[k] / (1 - 0.999**t)) + 1e-8)
        out, _ = self.forward(x)
        if loss == "ce":
            return float((out.argmax(1) == target).mean())
        return float(np.abs(1 / (1 + np.exp(-out)) - target).mean())

    def to_onnx(self, path: Path, sigmoid_out: bool) -> Path:
        nodes, inits, prev = [], [], "obs"
        n = len(self.params) // 2
        for i in range(n):
            inits += [numpy_helper.from_array(self.params[2 * i].astype(np.float32), f"W{i}"),
                      numpy_helper.from_array(self.params[2 * i + 1].astype(np.float32), f"b{i}")]
            nodes += [helper.make_node("MatMul", [prev, f"W{i}"], [f"m{i}"]),
                      helper.make_node("Add", [f"m{i}", f"b{i}"], [f"z{i}"])]
            prev = f"z{i}"
            if i < n - 1:
                nodes.append(helper.make_node("Relu", [prev], [f"a{i}"]))
                prev = f"a{i}"
        if sigmoid_out:
            nodes.append(helper.make_node("Sigmoid", [prev], ["action"]))
        else:
            nodes.append(helper.make_node("Identity", [prev], ["q_values"]))
        k = self.params[-1].shape[0]
        graph = helper.make_graph(nodes, "policy", [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, 17])],
                                  [helper.make_tensor_value_info("action" if sigmoid_out else "q_values",
                                                                 TensorProto.FLOAT, [1, k])], inits)
        onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)]), str(path))
        return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds per property (default: 60)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="bench_output", help="folder for the ONNX files, indexes and reports")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    x, actions = collect(20000, 4000, args.seed)
    disc = Mlp([17, 64, 64, 7], args.seed)
    acc = disc.fit(x, actions, "ce", seed=args.seed)
    cont = Mlp([17, 64, 64, 2], args.seed + 1)
    mae = cont.fit(x, np.clip(DISCRETE_MOTOR_TABLE[actions], 0.0, 1.0), "mse", seed=args.seed)
    print(f"fitted on {len(x)} observations: discrete accuracy {acc:.1%}, continuous mean abs error {mae:.3f}")
    for kind, net, sig in (("discrete", disc, False), ("continuous", cont, True)):
        model = net.to_onnx(out / f"dwa_{kind}.onnx", sig)
        cfg = VerifyConfig(model, PROPS / f"paper_{kind}.toml", args.timeout, args.workers, Method.SYMBOLIC, 60,
                           out / f"dwa_{kind}.shield", out / f"report_{kind}")
        results, _, _ = run_verify(cfg)
        print(f"\n{kind} network ({model}):")
        print(f"{'property':<10}{'result':>9}{'violation (proven)':>20}{'violation (upper)':>19}{'unknown':>9}"
              f"{'seconds':>9}   sampled estimate (95 % CI)")
        for spec, res in results:
            e = res.estimate
            print(f"{spec.name:<10}{res.outcome.name.lower():>9}{100 * res.violation_lower:>19.2f}%"
                  f"{100 * res.violation_upper:>18.2f}%{100 * (res.violation_upper - res.violation_lower):>8.2f}%"
                  f"{res.seconds:>9.0f}   {100 * e.value:.4f}% ({100 * e.ci_low:.4f} .. {100 * e.ci_high:.4f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
