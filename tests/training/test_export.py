"""The exported ONNX policies: contract, metadata, equality with torch, readable by the verifier."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from aquashield.shield.network import load_onnx
from aquashield.training.export import check_export, export_policy, policy_metadata
from aquashield.training.nets import Arch, PolicyNet, QNet


@pytest.mark.parametrize("arch", list(Arch))
@pytest.mark.parametrize("cls", [QNet, PolicyNet])
def test_export_follows_the_contract_and_equals_torch(tmp_path, arch, cls):
    torch.manual_seed(3)
    net = cls(arch)
    rng = np.random.default_rng(0)
    norm = (rng.random(17), 0.5 + rng.random(17)) if cls is PolicyNet else None
    path = export_policy(net, tmp_path / "p.onnx", policy_metadata(net, "algo", 11, "c0ffee"), norm)
    assert check_export(net, path, norm) < 1e-5
    model = onnx.load(str(path))
    names_in = [i.name for i in model.graph.input]
    names_out = [o.name for o in model.graph.output]
    head = "q" if cls is QNet else "motors"
    if arch is Arch.LSTM:
        assert names_in == ["obs", "h_in", "c_in"] and names_out == [head, "h_out", "c_out"]
    else:
        assert names_in == ["obs"] and names_out == [head]
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["aquashield.architecture"] == arch.value and meta["aquashield.seed"] == "11"
    assert meta["aquashield.commit"] == "c0ffee" and meta["aquashield.algorithm"] == "algo"
    assert json.loads(meta["aquashield.observation"])["size"] == 17
    assert json.loads(meta["aquashield.action"])["output"] == head
    # A batch of any size runs, and the verifier's float64 reading of the file agrees.
    sess = ort.InferenceSession(str(path))
    feeds = {"obs": rng.random((5, 17)).astype(np.float32)}
    if arch is Arch.LSTM:
        feeds |= {"h_in": np.zeros((5, 32), np.float32), "c_in": np.zeros((5, 32), np.float32)}
    y = sess.run(None, feeds)[0]
    ir = load_onnx(path)
    x = np.concatenate([feeds[n] for n, _ in ir.inputs], axis=1).astype(np.float64)
    assert np.allclose(ir.evaluate(x), y, atol=1e-5)


@pytest.mark.parametrize("motor_range", [(-1.0, 1.0), (0.0, 1.0)])
def test_continuous_export_keeps_the_motor_range(tmp_path, motor_range):
    torch.manual_seed(0)
    net = PolicyNet(Arch.MLP, motor_range=motor_range)
    with torch.no_grad():  # saturate the head, so that both ends of the range are reached
        net.mean.weight.mul_(200.0)
    path = export_policy(net, tmp_path / "p.onnx", policy_metadata(net, "ppo", 0, "x"))
    assert check_export(net, path) < 1e-5
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    action = json.loads(meta["aquashield.action"])
    assert (action["low"], action["high"]) == motor_range
    obs = np.random.default_rng(1).uniform(0, 1, (2000, 17)).astype(np.float32)
    y = ort.InferenceSession(str(path)).run(None, {"obs": obs})[0]
    assert y.min() >= motor_range[0] and y.max() <= motor_range[1]
    assert y.min() < motor_range[0] + 0.05 and y.max() > motor_range[1] - 0.05
    ir = load_onnx(path)  # the verifier reads the scaled head too
    assert np.allclose(ir.evaluate(obs[:50].astype(np.float64)), y[:50], atol=1e-5)


def test_a_wrong_export_is_caught(tmp_path):
    net = QNet(Arch.MLP)
    path = export_policy(net, tmp_path / "p.onnx", policy_metadata(net, "a", 0, "x"))
    with torch.no_grad():
        net.value.bias += 1.0
    from aquashield.training.errors import ExportError

    with pytest.raises(ExportError, match="differ by"):
        check_export(net, path)


def test_large_outputs_are_compared_relative_to_their_size(tmp_path):
    """Logits in the hundreds (a distilled student's) round in float32 beyond 1e-4 absolute,
    but a true difference of 1e-3 of their size is still caught."""
    net = QNet(Arch.MLP)
    with torch.no_grad():
        net.advantage.weight *= 2000.0
    path = export_policy(net, tmp_path / "p.onnx", policy_metadata(net, "a", 0, "x"))
    check_export(net, path)  # (logits near 250: about 1e-5 relative here)
    with torch.no_grad():
        scale = float(net(torch.ones(1, 17))[0].abs().max())
        net.value.bias += 2e-3 * scale
    from aquashield.training.errors import ExportError

    with pytest.raises(ExportError, match="relative above 1"):
        check_export(net, path)
