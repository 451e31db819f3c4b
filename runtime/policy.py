"""The policy: one onnxruntime session over an ONNX file that follows the policy contract.

Contract (docs/training.md): input ``obs`` float32 [N, 17]; recurrent policies also take
``h_in``/``c_in`` [N, 32] and return ``h_out``/``c_out``; the output is ``q`` [N, 7]
(discrete: the action is the argmax) or ``motors`` [N, 2] (continuous, in the motor range
that ``aquashield.action`` declares: [-1, 1], or [0, 1] for forward-only policies).
Metadata ``aquashield.*`` records the contracts and the scales of the observation.

The session is created once with one intra-op and one inter-op thread (a 17-64-32-64
network gains nothing from more, and the daemon's latency stays predictable), warmed up,
and stepped with the recurrent state carried between calls; :meth:`reset` zeroes the
state (a new target).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from aquashield.core.contract import N_OBS


class PolicyError(ValueError):
    """The ONNX file is missing, corrupt, or does not follow the policy contract."""


@dataclass(frozen=True)
class Decision:
    action: int | None
    """Discrete action index (None for continuous policies)."""
    motors: np.ndarray
    """(left, right) motor power the action means."""
    q: np.ndarray | None
    """Q values (discrete) or None."""


class Policy:
    def __init__(self, path: str | Path, warmup: int = 20):
        self.path = Path(path)
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            raise PolicyError(f"policy {self.path} does not exist; train one with `aquashield train`") from None
        self.sha256 = hashlib.sha256(data).hexdigest()
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own Fail/InvalidGraph types
            raise PolicyError(f"{self.path} is not a loadable ONNX model ({str(e).splitlines()[0][:200]}); "
                              "export it again with `aquashield train`") from None
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = [o.name for o in self.session.get_outputs()]
        if "obs" not in inputs:
            raise PolicyError(f"{self.path} has inputs {sorted(inputs)}; the policy contract needs 'obs' [N, {N_OBS}]")
        shape = inputs["obs"].shape
        if len(shape) != 2 or shape[1] != N_OBS:
            raise PolicyError(f"{self.path}: input 'obs' has shape {shape}; the contract is [N, {N_OBS}]")
        if "q" in outputs:
            self.discrete, self.output = True, "q"
        elif "motors" in outputs:
            self.discrete, self.output = False, "motors"
        else:
            raise PolicyError(f"{self.path} has outputs {outputs}; the contract needs 'q' [N, 7] or 'motors' [N, 2]")
        self.recurrent = "h_in" in inputs
        if self.recurrent and not ("c_in" in inputs and {"h_out", "c_out"} <= set(outputs)):
            raise PolicyError(f"{self.path}: a recurrent policy needs inputs h_in, c_in and outputs h_out, c_out")
        self.state_size = int(inputs["h_in"].shape[-1]) if self.recurrent else 0
        meta = self.session.get_modelmeta().custom_metadata_map
        self.metadata = dict(meta)
        try:
            action = json.loads(meta.get("aquashield.action", "{}"))
            self.observation_meta = json.loads(meta.get("aquashield.observation", "{}"))
        except ValueError as e:
            raise PolicyError(f"{self.path}: unreadable aquashield metadata ({e})") from None
        self.motor_table = None
        self.motor_range = None if self.discrete else _motor_range(action, self.path)
        if self.discrete:
            from aquashield.core.contract import DISCRETE_MOTOR_TABLE, check_motor_table

            try:  # a model without the table in its metadata flies the contract's
                self.motor_table = check_motor_table(action.get("motor_table", DISCRETE_MOTOR_TABLE))
            except ValueError as e:
                raise PolicyError(f"{self.path}: metadata aquashield.action: {e}; export the policy again with "
                                  "`aquashield train`") from None
        self._outputs = [self.output, "h_out", "c_out"] if self.recurrent else [self.output]
        self.reset()
        for _ in range(warmup):
            self.evaluate(np.full(N_OBS, 0.5, np.float32), advance=False)

    def state_vector(self) -> np.ndarray:
        """The recurrent state the next decision starts from, in the network's input order after
        ``obs`` (how the verifier extends a property's input box); empty for feed-forward policies."""
        if not self.recurrent:
            return np.zeros(0, np.float32)
        parts = {"h_in": self.h[0], "c_in": self.c[0]}
        return np.concatenate([parts[i.name] for i in self.session.get_inputs() if i.name in parts])

    def reset(self) -> None:
        """Zeroes the recurrent state (a new episode: a new target)."""
        if self.recurrent:
            self.h = np.zeros((1, self.state_size), np.float32)
            self.c = np.zeros((1, self.state_size), np.float32)

    def evaluate(self, obs: np.ndarray, advance: bool = True) -> np.ndarray:
        """The raw output (q or motors, shape (7,) or (2,)) for one observation."""
        feed = {"obs": np.asarray(obs, np.float32).reshape(1, N_OBS)}
        if self.recurrent:
            feed["h_in"], feed["c_in"] = self.h, self.c
        out = self.session.run(self._outputs, feed)
        if self.recurrent and advance:
            self.h, self.c = out[1], out[2]
        return out[0][0]

    def decide(self, obs: np.ndarray) -> Decision:
        y = self.evaluate(obs)
        if self.discrete:
            a = int(np.argmax(y))
            return Decision(a, self.motor_table[a].copy(), y.astype(np.float64))
        return Decision(None, np.clip(y.astype(np.float64), *self.motor_range), None)


def _motor_range(action: dict, path: Path) -> tuple[float, float]:
    """The (low, high) motor power a continuous policy declares in ``aquashield.action``;
    [0, 1] when it declares none (the contract before astern thrust)."""
    low, high = action.get("low", 0.0), action.get("high", 1.0)
    ok = all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in (low, high))
    if not ok or not -1.0 <= low < high <= 1.0:
        raise PolicyError(f"{path}: metadata aquashield.action declares motor range low={low!r}, high={high!r}; "
                          "it must satisfy -1 <= low < high <= 1 (export the policy again with `aquashield train`)")
    return float(low), float(high)
