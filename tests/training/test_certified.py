"""Certified training's bounds equal the verifier's on the same boxes, are sound, and the loss
makes a network provable."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aquashield.shield.bab import Method, Outcome, verify
from aquashield.shield.bounds import interval_bounds as shield_interval
from aquashield.shield.chain import Chain
from aquashield.shield.network import load_onnx
from aquashield.shield.spec import PROPERTY_DIR, load_decision_properties
from aquashield.training.certified import CertifiedConfig, CertifiedLoss, affine_chain, crown_ibp_lower, interval_bounds
from aquashield.training.export import export_policy, policy_metadata
from aquashield.training.nets import Arch, PolicyNet, QNet


def _export(net, path):
    return export_policy(net, path, policy_metadata(net, "distill", 0, "test"))


def _boxes(rng, B: int, width: float):
    lo = rng.uniform(0, 1 - width, (B, 17))
    return lo, lo + width


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_bounds_equal_the_verifiers_on_the_same_boxes(tmp_path, kind):
    torch.manual_seed(0)
    net = QNet(Arch.MLP) if kind == "discrete" else PolicyNet(Arch.MLP)
    path = _export(net, tmp_path / "p.onnx")
    vnet = load_onnx(path)
    # the verifier's network up to the head's affine map: the ONNX graph less the sigmoid scaling
    chain = Chain.of(vnet)
    rng = np.random.default_rng(0)
    lo, hi = _boxes(rng, 40, 0.3)
    layers = [(w.detach().double(), b.detach().double()) for w, b in affine_chain(net)]
    tl, tu = interval_bounds(layers, torch.as_tensor(lo), torch.as_tensor(hi))
    if kind == "discrete":
        sl, su = shield_interval(vnet, lo, hi)
    else:  # the pre-sigmoid values: the chain's value before its first sigmoid
        vals = chain.interval(lo, hi)
        sl, su = vals[[i for i, s in enumerate(chain.steps) if not s.affine][-1] - 1]
    tol = 1e-9 * (1 + np.abs(sl))  # float32 weights exported exactly; the verifier rounds outward
    assert (np.abs(tl.numpy() - sl) <= tol).all()
    assert (np.abs(tu.numpy() - su) <= tol).all()
    assert (tl.numpy() >= sl - 1e-12).all() and (tu.numpy() <= su + 1e-12).all()  # the verifier's are wider


def test_crown_ibp_is_sound_and_tighter_than_intervals():
    torch.manual_seed(1)
    net = QNet(Arch.MLP).double()
    layers = affine_chain(net)
    rng = np.random.default_rng(1)
    lo, hi = (torch.as_tensor(a) for a in _boxes(rng, 30, 0.2))
    C = torch.as_tensor(rng.normal(size=(5, 7)))
    cl = crown_ibp_lower(layers, lo, hi, C).detach()
    il = interval_bounds(layers, lo, hi, C)[0].detach()
    x = lo[:, None] + (hi - lo)[:, None] * torch.rand(30, 3000, 17, dtype=torch.float64)
    with torch.no_grad():
        y = net(x.reshape(-1, 17))[0].reshape(30, 3000, 7) @ C.T
    assert (y.min(dim=1).values >= cl - 1e-9).all()
    assert (cl > il).float().mean() > 0.9


def test_the_loss_makes_a_network_provable(tmp_path):
    """A few hundred steps of the bound hinge on the full property boxes alone: the verifier
    then proves theta0 on its whole box, which it cannot for the untrained network."""
    torch.manual_seed(0)
    net = QNet(Arch.MLP)
    props = load_decision_properties(PROPERTY_DIR / "paper_discrete.toml")[:1]
    before = _export(net, tmp_path / "before.onnx")
    cfg = CertifiedConfig(weight=1.0, boxes=16, start_width=0.1, ramp_fits=2, margin=0.5)
    loss_fn = CertifiedLoss(props, True, cfg)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    for step in range(300):
        loss = loss_fn(net, rng, fit=step // 100)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = _export(net, tmp_path / "after.onnx")
    r0 = verify(load_onnx(before), props[0], Method.SYMBOLIC, timeout_s=5, max_depth=6)
    r1 = verify(load_onnx(after), props[0], Method.SYMBOLIC, timeout_s=20)
    assert r0.outcome is not Outcome.HOLDS
    assert r1.outcome is Outcome.HOLDS and r1.violation_upper == 0.0


def test_the_width_curriculum_reaches_the_whole_box():
    cfg = CertifiedConfig(weight=1.0, start_width=0.1, ramp_fits=4)
    assert cfg.width(0) == pytest.approx(0.1) and cfg.width(2) == pytest.approx(0.55)
    assert cfg.width(4) == cfg.width(10) == 1.0
    props = load_decision_properties(PROPERTY_DIR / "paper_discrete.toml")
    boxes = CertifiedLoss(props, True, cfg).sample(np.random.default_rng(0), fit=1)
    for (k, lo, hi), p in zip(boxes, props, strict=True):
        assert props[k] is p
        plo, phi = (torch.as_tensor(a, dtype=torch.float32) for a in p.boxes[0])
        assert (lo >= plo - 1e-6).all() and (hi <= phi + 1e-6).all()
        assert torch.allclose(hi - lo, (phi - plo) * cfg.width(1), atol=1e-5)


def test_a_wrong_setting_is_refused_by_name():
    with pytest.raises(ValueError, match="certified_start_width"):
        CertifiedConfig(start_width=0.0)
