"""The MILP decision of single boxes: every box it proves is sampled densely and holds, every
counterexample it returns is one, and it decides boxes the bounds leave open."""

from __future__ import annotations

import numpy as np

from aquashield.shield.bab import Method, _spec_net, decide_batch
from aquashield.shield.chain import Chain
from aquashield.shield.milp import decide_box
from aquashield.shield.network import load_onnx
from aquashield.shield.spec import Spec, argmax_clauses
from tests.shield.nets import mlp


def test_milp_decisions_are_sound_and_complete_on_small_relu_networks(tmp_path):
    rng = np.random.default_rng(5)
    decided = holds = refuted = 0
    for seed in range(4):
        net = load_onnx(mlp(tmp_path / f"m{seed}.onnx", [4, 12, 12, 3], ["Relu", "Relu"], seed=seed))
        for trial in range(4):
            c = rng.uniform(-1, 1, 4)
            w = rng.uniform(0.2, 1.0, 4)
            lo, hi = c - w, c + w
            spec = Spec("argmax", ((lo, hi),), argmax_clauses([int(trial % 3)], 3), 3, (int(trial % 3),))
            snet, rows, chain = _spec_net(net, spec)
            r = decide_box(chain, rows, lo, hi, time_limit_s=20)
            assert r.holds is not None, "small networks are decided within the limit"
            decided += 1
            pts = lo + (hi - lo) * rng.random((40000, 4))
            bad = spec.is_counterexample(net.evaluate(pts))
            if r.holds:
                holds += 1
                assert not bad.any(), "a box the MILP proves has a sampled counterexample"
            else:
                refuted += 1
                assert spec.contains(r.point[None])[0] and spec.is_counterexample(net.evaluate(r.point[None]))[0]
    assert holds and refuted and decided == 16


def test_milp_decides_boxes_the_bounds_leave_open(tmp_path):
    net = load_onnx(mlp(tmp_path / "m.onnx", [5, 20, 20, 4], ["Relu", "Relu"], seed=2))
    rng = np.random.default_rng(0)
    opened = 0
    for _ in range(30):
        c = rng.uniform(-1, 1, 5)
        lo, hi = c - 0.6, c + 0.6
        spec = Spec("argmax", ((lo, hi),), argmax_clauses([0], 4), 4, (0,))
        if decide_batch(net, spec, Method.SYMBOLIC, lo[None], hi[None], search=False).labels[0] != 2:
            continue
        snet, rows, chain = _spec_net(net, spec)
        r = decide_box(chain, rows, lo, hi, time_limit_s=20)
        opened += r.holds is not None
    assert opened >= 3


def test_only_relu_chains_are_encoded(tmp_path):
    net = load_onnx(mlp(tmp_path / "t.onnx", [3, 4, 2], ["Tanh"], seed=0))
    chain = Chain.of(net)
    try:
        decide_box(chain, [slice(0, 2)], np.zeros(3), np.ones(3))
    except ValueError as e:
        assert "ReLU" in str(e)
    else:  # pragma: no cover
        raise AssertionError("a tanh chain was encoded")
