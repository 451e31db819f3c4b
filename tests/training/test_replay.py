"""Prioritized replay and n-step returns on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from aquashield.training.replay import NStep, PrioritizedReplay, SumTree, Transition


def test_sum_tree_totals_and_prefix_search():
    t = SumTree(5)
    t.set([0, 1, 2, 3, 4], [1.0, 2.0, 3.0, 0.0, 4.0])
    assert t.total == 10.0
    # prefix sums: [0,1) -> 0, [1,3) -> 1, [3,6) -> 2, [6,10) -> 4 (slot 3 has no mass)
    assert t.find(np.array([0.0, 0.99, 1.0, 2.99, 3.0, 5.99, 6.0, 9.99])).tolist() == [0, 0, 1, 1, 2, 2, 4, 4]
    t.set([2, 2], [5.0, 0.5])  # the last write wins
    assert t.get([2])[0] == 0.5 and t.total == 7.5


def test_sum_tree_sampling_follows_priorities():
    t = SumTree(4)
    t.set(np.arange(4), [1.0, 0.0, 3.0, 6.0])
    rng = np.random.default_rng(0)
    draws = np.concatenate([t.sample(100, rng) for _ in range(400)])
    freq = np.bincount(draws, minlength=4) / draws.size
    assert freq[1] == 0.0
    assert freq[[0, 2, 3]] == pytest.approx([0.1, 0.3, 0.6], abs=0.01)


def test_sum_tree_rejects_bad_priorities():
    t = SumTree(3)
    with pytest.raises(ValueError, match="finite and >= 0"):
        t.set([0], [float("nan")])


def test_n_step_returns_and_discounts():
    g = 0.9
    ns = NStep(1, 3, g)
    out = []
    for k, r in enumerate([1.0, 2.0, 3.0, 4.0]):
        out += ns.push(0, np.array([k]), k, r, np.array([k + 1]), terminated=(k == 3), truncated=False)
    # Full windows: (s0: 1 + .9*2 + .81*3, bootstrap .729 from s3), (s1: 2 + .9*3 + .81*4, terminal), then the tail.
    assert [int(t.obs[0]) for t in out] == [0, 1, 2, 3]
    assert out[0].reward == pytest.approx(1 + g * 2 + g**2 * 3) and out[0].discount == pytest.approx(g**3)
    assert int(out[0].next_obs[0]) == 3
    assert out[1].reward == pytest.approx(2 + g * 3 + g**2 * 4) and out[1].discount == 0.0
    assert out[2].reward == pytest.approx(3 + g * 4) and out[2].discount == 0.0
    assert out[3].reward == pytest.approx(4.0) and out[3].discount == 0.0
    assert all(int(t.next_obs[0]) == 4 for t in out[1:])


def test_truncation_bootstraps_the_tail():
    ns = NStep(2, 3, 0.5)
    ns.push(1, np.array([0]), 0, 1.0, np.array([1]), False, False)
    out = ns.push(1, np.array([1]), 0, 1.0, np.array([2]), False, True)
    assert [t.reward for t in out] == [1.5, 1.0]
    assert [t.discount for t in out] == [0.25, 0.5]  # gamma^k for a k-step tail, not 0
    assert ns.push(0, np.array([0]), 0, 1.0, np.array([1]), False, False) == []  # env 0 is independent


def test_importance_weights_and_priority_updates():
    rb = PrioritizedReplay(8, 1, alpha=1.0, eps=0.0, seed=0)
    for k in range(4):
        rb.add(Transition(np.array([k]), k, 0.0, np.array([k]), 0.9))
    rb.update(np.arange(4), np.array([1.0, 1.0, 2.0, 4.0]))  # P = [1, 1, 2, 4] / 8
    idx, w = rb.sample(64, beta=1.0)
    p = np.array([1, 1, 2, 4])[idx] / 8
    want = (4 * p) ** -1.0 / (4 * 1 / 8) ** -1.0
    assert np.allclose(w, want)
    assert w.max() == pytest.approx(1.0) and w.min() == pytest.approx(0.25)
    rb.add(Transition(np.array([9]), 0, 0.0, np.array([9]), 0.9))
    assert rb.tree.get([4])[0] == pytest.approx(4.0)  # new transitions enter at the largest priority


def test_ring_buffer_overwrites_the_oldest_and_round_trips_its_state():
    rb = PrioritizedReplay(3, 1, seed=1)
    for k in range(5):
        rb.add(Transition(np.array([k]), k, float(k), np.array([k]), 0.9))
    assert len(rb) == 3 and sorted(rb.action.tolist()) == [2, 3, 4]
    other = PrioritizedReplay(3, 1, seed=7)
    other.load_state_dict(rb.state_dict())
    assert np.array_equal(other.sample(16, 0.5)[0], rb.sample(16, 0.5)[0])
