"""The batched chain bounds: sound on random ReLU/tanh/sigmoid chains, at least as tight as the
generic back-substitution sweep, and used by the verifier."""

from __future__ import annotations

import numpy as np
import pytest

from aquashield.shield.bounds import backsub_values, interval_bounds
from aquashield.shield.chain import Chain
from aquashield.shield.network import load_onnx
from tests.shield.nets import lstm_policy, mlp
from tests.shield.test_bounds import random_boxes

ACTS = [["Relu", "Relu", "Relu"], ["Tanh", "Sigmoid", "Relu"], ["Sigmoid", "Tanh", "Tanh"], ["Relu", "Sigmoid"]]


@pytest.mark.parametrize("acts", ACTS)
def test_chain_bounds_are_sound(tmp_path, acts):
    rng = np.random.default_rng(len(acts) * 7 + len(acts[0]))
    sizes = [6, 16, 16, 8, 4][:len(acts) + 2]
    for seed in range(3):
        net = load_onnx(mlp(tmp_path / f"m{seed}.onnx", sizes, acts, seed=seed))
        chain = Chain.of(net)
        assert chain is not None
        for scale in (0.05, 0.5, 3.0):
            lo, hi = random_boxes(rng, 24, 6, scale)
            for bounds in (chain.crown(lo, hi, neuron_chunk=5), chain.interval_bounds(lo, hi)):
                pts = lo[:, None, :] + (hi - lo)[:, None, :] * rng.random((24, 400, 6))
                pts[:, 0], pts[:, 1] = lo, hi
                y = net.evaluate(pts.reshape(-1, 6)).reshape(24, 400, -1)
                assert (y >= bounds.lower[:, None, :]).all()
                assert (y <= bounds.upper[:, None, :]).all()


@pytest.mark.parametrize("acts", ACTS)
def test_forward_symbolic_and_inherited_bounds_are_sound(tmp_path, acts):
    """CROWN on forward-symbolic intermediates, and CROWN started from a parent box's bounds
    (only the neurons left unstable bounded again): sound, and the inherited bounds are
    never loosened."""
    rng = np.random.default_rng(5 + len(acts))
    sizes = [6, 24, 24, 8, 4][:len(acts) + 2]
    for seed in range(3):
        net = load_onnx(mlp(tmp_path / f"m{seed}.onnx", sizes, acts, seed=seed))
        chain = Chain.of(net)
        for scale in (0.05, 0.5, 3.0):
            plo, phi = random_boxes(rng, 24, 6, scale)
            parent = chain.crown(plo, phi)
            lo = plo + (phi - plo) * rng.uniform(0.0, 0.5, plo.shape)
            hi = lo + (phi - lo) * rng.uniform(0.0, 1.0, plo.shape)
            fs = chain.crown(lo, hi, intermediate="symbolic")
            child = chain.crown(lo, hi, known=parent.pre)
            ibp = chain.crown_ibp(lo, hi, known=parent.pre)
            for (cl, cu), (pl, pu) in zip(child.pre, parent.pre, strict=True):
                assert (cl >= pl).all() and (cu <= pu).all()
            pts = lo[:, None, :] + (hi - lo)[:, None, :] * rng.random((24, 400, 6))
            pts[:, 0], pts[:, 1] = lo, hi
            y = net.evaluate(pts.reshape(-1, 6)).reshape(24, 400, -1)
            for b in (fs, child, ibp):
                assert (y >= b.lower[:, None, :]).all() and (y <= b.upper[:, None, :]).all()


@pytest.mark.parametrize("acts", ACTS)
def test_single_precision_crown_ibp_is_sound_and_close_to_double(tmp_path, acts):
    rng = np.random.default_rng(11 + len(acts))
    sizes = [6, 32, 32, 16, 4][:len(acts) + 2]
    for seed in range(3):
        net = load_onnx(mlp(tmp_path / f"m{seed}.onnx", sizes, acts, seed=seed))
        chain = Chain.of(net)
        for scale in (0.0, 0.01, 0.3, 3.0):
            lo, hi = random_boxes(rng, 300, 6, scale) if scale else (np.zeros((300, 6)),) * 2
            if not scale:  # point boxes: the bounds are near-exact, so a missing rounding term shows
                lo = hi = rng.uniform(-2, 2, (300, 6))
            fast = chain.crown_ibp(lo, hi, chunk=64)
            ref = chain.crown(lo, hi, intermediate="interval")
            pts = lo[:, None, :] + (hi - lo)[:, None, :] * rng.random((300, 50, 6))
            pts[:, 0], pts[:, 1] = lo, hi
            y = net.evaluate(pts.reshape(-1, 6)).reshape(300, 50, -1)
            assert (y >= fast.lower[:, None, :]).all() and (y <= fast.upper[:, None, :]).all()
            # single precision costs a little tightness, never much
            tol = 1e-3 * (1.0 + np.abs(ref.lower) + (ref.upper - ref.lower))
            assert (fast.lower >= ref.lower - tol).all() and (fast.upper <= ref.upper + tol).all()
            assert fast.coef.shape == (300, sizes[-1], 6)


def test_single_precision_crown_ibp_keeps_the_rounding_of_large_weights(tmp_path):
    """Weights and inputs in the hundreds: float32 products lose whole units there."""
    net = load_onnx(mlp(tmp_path / "m.onnx", [4, 64, 64, 3], ["Relu", "Relu"], seed=5))
    for op in net.ops:
        if getattr(op, "weights", None):
            op.weights[0][...] *= 40.0
    chain = Chain.of(net)
    rng = np.random.default_rng(2)
    x = rng.uniform(-300, 300, (500, 4))
    b = chain.crown_ibp(x, x)
    y = net.evaluate(x)
    assert (b.lower <= y).all() and (y <= b.upper).all()
    assert ((b.upper - b.lower) > 0).all()


def test_chain_crown_is_no_looser_than_the_generic_sweep(tmp_path):
    rng = np.random.default_rng(3)
    net = load_onnx(mlp(tmp_path / "m.onnx", [5, 24, 24, 3], ["Relu", "Relu"], seed=1))
    lo, hi = random_boxes(rng, 64, 5, 0.6)
    b = Chain.of(net).crown(lo, hi)
    gl, gu = backsub_values(net, lo, hi)[net.outputs[0]]
    il, iu = interval_bounds(net, lo, hi)
    slack = 1e-9 * (1 + np.abs(gl))
    assert (b.lower >= gl - slack).all() and (b.upper <= gu + slack).all()
    assert (b.lower > il + 1e-6).mean() > 0.5  # and tighter than intervals on most boxes
    # the coefficients of each lower bound on the input: one row per output
    assert b.coef.shape == (64, 3, 5)


def test_networks_that_are_not_chains_are_refused(tmp_path):
    assert Chain.of(load_onnx(lstm_policy(tmp_path / "l.onnx"))) is None
