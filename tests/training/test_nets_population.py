"""The paper's network, its sequence mode, and the population operators."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aquashield.training.nets import Arch, Body, QNet
from aquashield.training.population import PopulationConfig, crossover, load_params, mutate, policy_params


def test_sequence_mode_equals_stepping_with_resets():
    torch.manual_seed(0)
    body = Body(Arch.LSTM)
    T, B = 9, 3
    obs = torch.rand(T, B, 17)
    starts = torch.zeros(T, B, dtype=torch.bool)
    starts[3, 0] = starts[6, 2] = starts[6, 1] = True
    s0 = (torch.randn(B, 32), torch.randn(B, 32))
    seq, (h_end, c_end) = body.sequence(obs, starts, s0)
    h, c = s0
    for t in range(T):
        keep = (~starts[t]).float()[:, None]
        f, (h, c) = body(obs[t], (h * keep, c * keep))
        assert torch.allclose(seq[t], f, atol=1e-6)
    assert torch.allclose(h_end, h, atol=1e-6) and torch.allclose(c_end, c, atol=1e-6)


def test_dueling_head_folds_into_one_linear_map():
    net = QNet(Arch.MLP)
    f = torch.randn(5, 64)
    w, b = net.folded_head()
    assert torch.allclose(net.head(f), f @ w.T + b, atol=1e-5)
    assert torch.allclose(net.head(f).mean(1), net.value(f)[:, 0], atol=1e-5)  # mean(A) is subtracted


def test_mutation_touches_the_stated_share_of_weights_with_the_stated_scale():
    net = QNet(Arch.LSTM)
    base = policy_params(net)
    child = mutate(base, 0.2, 0.15, np.random.default_rng(0))
    delta = torch.cat([(child[k] - base[k]).flatten() for k in base])
    n = delta.numel()
    changed = delta != 0
    share = float(changed.float().mean())
    assert abs(share - 0.2) < 4 * np.sqrt(0.2 * 0.8 / n)  # binomial, 4 sigma
    assert float(delta[changed].std()) == pytest.approx(0.15, rel=0.05)
    assert all(torch.equal(base[k], policy_params(net)[k]) for k in base)  # the parent is untouched


def test_crossover_is_the_stated_average_and_loads_back():
    a, b = QNet(Arch.MLP), QNet(Arch.MLP)
    pa, pb = policy_params(a), policy_params(b)
    mix = crossover(pa, pb, 0.6)
    for k in pa:
        assert torch.allclose(mix[k], 0.6 * pa[k] + 0.4 * pb[k])
    load_params(a, mix)
    assert all(torch.equal(policy_params(a)[k], mix[k]) for k in mix)
    with pytest.raises(ValueError, match=r"tau 1\.5"):
        crossover(pa, pb, 1.5)
    with pytest.raises(ValueError, match="probability 2"):
        mutate(pa, 2, 0.1, np.random.default_rng(0))


@pytest.mark.parametrize("field, value, message", [
    ("every", 0, "every = 0 must be an integer of at least 1"),
    ("children", 0, "children = 0 must be an integer of at least 1"),
    ("children", 2.5, "children = 2.5 must be an integer"),
    ("workers", True, "workers = True must be an integer"),
    ("mut_p", 1.2, r"mut_p = 1.2 must lie in \[0, 1\]"),
    ("tau", float("nan"), r"tau = nan must lie in \[0, 1\]"),
    ("replay_share", -0.1, r"replay_share = -0.1 must lie in \[0, 1\]"),
    ("mut_v", float("inf"), "mut_v = inf must be a finite standard deviation"),
    ("mut_v", -0.15, "mut_v = -0.15 must be a finite standard deviation"),
])
def test_population_settings_are_checked_where_they_are_made(field, value, message):
    with pytest.raises(ValueError, match=message):
        PopulationConfig(**{field: value})
    PopulationConfig(tau=1.0, replay_share=0.0, mut_p=0.0, mut_v=0.0, children=1)  # the edges are valid
