"""An ensemble of exported policies is one feed-forward model whose output is their mean."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from aquashield.core.files import relative
from aquashield.runtime.policy import Policy
from aquashield.shield.network import load_onnx
from aquashield.training.ensemble import EnsembleError, average_models
from aquashield.training.export import export_policy, policy_metadata
from aquashield.training.nets import Arch, PolicyNet, QNet


def _members(tmp_path, cls, n: int, arch: Arch = Arch.MLP) -> list:
    paths = []
    for k in range(n):
        torch.manual_seed(k)
        net = cls(arch)
        norm = (np.full(17, 0.1 * k), np.full(17, 1.0 + k)) if cls is PolicyNet else None
        paths.append(export_policy(net, tmp_path / f"m{k}.onnx", policy_metadata(net, "per", k, "c0ffee"), norm))
    return paths


def _run(path, x: np.ndarray) -> np.ndarray:
    return ort.InferenceSession(str(path)).run(None, {"obs": x})[0]


@pytest.mark.parametrize("cls", [QNet, PolicyNet])
def test_the_ensemble_outputs_the_mean_of_its_members(tmp_path, cls):
    members = _members(tmp_path, cls, 3)
    path = tmp_path / "ensemble.onnx"
    onnx.save(average_models(members), str(path))
    x = np.random.default_rng(0).random((50, 17)).astype(np.float32)
    mean = np.mean([_run(m, x) for m in members], axis=0)
    assert np.allclose(_run(path, x), mean, atol=1e-5)
    assert not np.allclose(_run(members[0], x), mean, atol=1e-3)  # the members differ
    # The verifier reads it as the same function, and the runtime takes it as a policy.
    assert np.allclose(load_onnx(path).evaluate(x.astype(np.float64)), mean, atol=1e-5)
    pol = Policy(path)
    assert pol.discrete == (cls is QNet)
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    first = {p.key: p.value for p in onnx.load(str(members[0])).metadata_props}
    assert meta["aquashield.action"] == first["aquashield.action"]
    listing = json.loads(meta["aquashield.ensemble"])
    assert [e["model"] for e in listing] == [relative(m) for m in members]
    assert [e["seed"] for e in listing] == ["0", "1", "2"]


def test_members_that_cannot_be_averaged_are_refused_with_the_reason(tmp_path):
    for sub in ("q", "p", "l"):
        (tmp_path / sub).mkdir()
    q, pi = _members(tmp_path / "q", QNet, 2), _members(tmp_path / "p", PolicyNet, 1)
    with pytest.raises(EnsembleError, match="at least 2 members"):
        average_models(q[:1])
    with pytest.raises(EnsembleError, match="share one network structure"):
        average_models([q[0], pi[0]])
    lstm = _members(tmp_path / "l", QNet, 2, Arch.LSTM)
    with pytest.raises(EnsembleError, match="only feed-forward policies"):
        average_models(lstm)
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(EnsembleError, match="not a readable ONNX model"):
        average_models([bad, q[0]])
