"""The recurrent-state invariant contains every state reached from zero by random rollouts."""

from __future__ import annotations

import numpy as np

from shield.invariant import state_invariant
from shield.network import load_onnx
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
