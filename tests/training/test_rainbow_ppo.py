"""Rainbow's double-Q target and PPO's objective and advantages on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from training.nets import Arch
from training.ppo import PPO, RunningNorm, clipped_surrogate, gae
from training.rainbow import Rainbow


class _FixedQ(nn.Module):
    def __init__(self, q):
        super().__init__()
        self.q = torch.as_tensor(q, dtype=torch.float32)

    def forward(self, obs, state=None):
        return self.q[: obs.shape[0]], None


def test_double_q_target_picks_with_online_and_values_with_target():
    agent = Rainbow(Arch.MLP, 1)
    agent.q = _FixedQ([[0.0, 5.0, 1.0, 0, 0, 0, 0], [9.0, 0.0, 0.0, 0, 0, 0, 0]])
    agent.target = _FixedQ([[10.0, 2.0, 30.0, 0, 0, 0, 0], [4.0, 7.0, 0.0, 0, 0, 0, 0]])
    y = agent.td_targets(torch.tensor([1.0, 0.5]), torch.tensor([0.9**3, 0.0]), torch.zeros(2, 17), None)
    # row 0: online argmax is action 1 -> target value 2 (not the target's max 30); row 1 is terminal
    assert y.tolist() == pytest.approx([1.0 + 0.729 * 2.0, 0.5])


def test_epsilon_decays_per_episode_to_its_floor():
    agent = Rainbow(Arch.MLP, 2)
    agent.end_episodes(10)
    assert agent.epsilon == pytest.approx(0.995**10)
    agent.end_episodes(2000)
    assert agent.epsilon == 0.02


def test_gae_matches_a_hand_computation():
    r = np.array([[1.0], [0.0], [2.0]])
    v = np.array([[0.5], [1.0], [0.0]])
    done = np.array([[0.0], [1.0], [0.0]])
    adv, ret = gae(r, v, done, last_value=np.array([3.0]), gamma=0.9, lam=0.8)
    d2 = 2.0 + 0.9 * 3.0 - 0.0          # step 2 bootstraps from the last value
    d1 = 0.0 - 1.0                      # step 1 ends its episode: no bootstrap, no carry
    d0 = 1.0 + 0.9 * 1.0 - 0.5
    assert adv[:, 0].tolist() == pytest.approx([d0 + 0.9 * 0.8 * d1, d1, d2])
    assert np.allclose(ret, adv + v)


def test_clipped_surrogate_clips_only_in_the_improving_direction():
    old = torch.zeros(4)
    new = torch.log(torch.tensor([1.5, 0.5, 1.5, 0.5]))
    adv = torch.tensor([1.0, 1.0, -1.0, -1.0])
    # ratios 1.5, 0.5, 1.5, 0.5 with eps 0.2: min(rA, clip(r)A) = 1.2, 0.5, -1.5, -0.8
    loss = clipped_surrogate(new, old, adv, 0.2)
    assert float(loss) == pytest.approx(-(1.2 + 0.5 - 1.5 - 0.8) / 4)


def test_running_norm_matches_batch_statistics():
    x = np.random.default_rng(0).normal(3.0, 2.0, (1000, 3))
    n = RunningNorm(3, eps=0.0)
    for chunk in np.array_split(x, 7):
        n.update(chunk)
    assert np.allclose(n.mean, x.mean(0)) and np.allclose(n.var, x.var(0))


@pytest.mark.parametrize("cls", [Rainbow, PPO])
def test_begin_episodes_zeroes_only_the_new_episodes_state(cls):
    agent = cls(Arch.LSTM, 3)
    obs = np.random.default_rng(0).random((3, 17)).astype(np.float32)
    agent.act(obs)
    h = agent.state[0].clone()
    assert (h.abs().sum(1) > 0).all()
    agent.begin_episodes(np.array([False, True, False]))
    assert torch.equal(agent.state[0][0], h[0]) and torch.equal(agent.state[0][2], h[2])
    assert float(agent.state[0][1].abs().sum()) == 0.0 and float(agent.state[1][1].abs().sum()) == 0.0
