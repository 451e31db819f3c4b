"""The recurrent-state invariant contains every state reached from zero by random rollouts."""

from __future__ import annotations

import numpy as np

from aquashield.shield.invariant import state_invariant
from aquashield.shield.network import load_onnx
from tests.shield.nets import lstm_policy


def test_invariant_contains_reachable_states_and_is_closed(tmp_path):
    net = load_onnx(lstm_policy(tmp_path / "l.onnx", seed=3))
    obs_lo, obs_hi = np.zeros(6), np.ones(6)
    lo, hi, note = state_invariant(net, obs_lo, obs_hi)
    assert "post-fixed point" in note and (lo <= 0).all() and (hi >= 0).all()
    rng = np.random.default_rng(0)
    state = np.zeros((500, lo.size))
    for _ in range(200):  # 500 rollouts of 200 steps with random observations in the box
        obs = rng.uniform(obs_lo, obs_hi, (500, 6))
        vals = net.run(np.concatenate([obs, state], axis=1))
        state = np.concatenate([vals[v] for _, v in net.recurrent], axis=1)
        assert (state >= lo).all() and (state <= hi).all()
    # Closedness on samples: any state in S maps into S.
    s = rng.uniform(lo, hi, (2000, lo.size))
    vals = net.run(np.concatenate([rng.uniform(obs_lo, obs_hi, (2000, 6)), s], axis=1))
    nxt = np.concatenate([vals[v] for _, v in net.recurrent], axis=1)
    assert (nxt >= lo).all() and (nxt <= hi).all()


def _sticky_lstm(tmp_path):
    """The test LSTM with its forget gate pinned near 1: the cell state can drift for ever."""
    import onnx
    from onnx import numpy_helper

    path = lstm_policy(tmp_path / "s.onnx", seed=3)
    model = onnx.load(str(path))
    for init in model.graph.initializer:
        if init.name == "Bl":
            b = numpy_helper.to_array(init).copy()
            h = b.shape[1] // 8
            b[0, 2 * h:3 * h] = 12.0  # ONNX gate order i, o, f, c: the forget gate's input bias
            init.CopyFrom(numpy_helper.from_array(b, "Bl"))
    onnx.save(model, str(path))
    return load_onnx(path)


def test_a_drifting_cell_state_gets_the_bounded_horizon_box(tmp_path):
    import pytest

    from aquashield.shield.network import NetworkError

    net = _sticky_lstm(tmp_path)
    obs_lo, obs_hi = np.zeros(6), np.ones(6)
    with pytest.raises(NetworkError, match="--state-horizon"):
        state_invariant(net, obs_lo, obs_hi)
    lo, hi, note = state_invariant(net, obs_lo, obs_hi, horizon=40)
    assert "within 40 steps" in note
    assert np.abs(np.concatenate([lo, hi])).max() > 1.5  # the cell state is allowed to grow past the h range
    rng = np.random.default_rng(1)
    state = np.zeros((500, lo.size))
    for _ in range(40):  # every state of every 40-step rollout from zero lies in the box
        vals = net.run(np.concatenate([rng.uniform(obs_lo, obs_hi, (500, 6)), state], axis=1))
        state = np.concatenate([vals[v] for _, v in net.recurrent], axis=1)
        assert (state >= lo).all() and (state <= hi).all()
