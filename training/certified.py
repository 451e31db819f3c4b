"""Bound-based losses over sub-boxes of the property boxes (certified training), in torch.

A feed-forward policy is a chain of affine maps with ReLUs between them
(:func:`affine_chain`): Dense 64 ReLU, Dense 64 ReLU, then the head as one affine map (the
dueling Q head folded, or the motor head's pre-sigmoid layer). Over a box of observations
two sound bounds of a linear function ``C z`` of the last affine map's output ``z`` are
computed, differentiably:

* :func:`interval_bounds` - interval arithmetic (IBP; Gowal et al., 2018), with ``C`` folded
  into the last layer;
* :func:`crown_ibp_lower` - CROWN-IBP (Zhang et al., ICLR 2020): every hidden layer's
  pre-activation bounds by intervals, the output by one backward linear relaxation pass
  (triangle upper lines, the adaptive lower slope 0 or 1).

Both are the shield's own rules (:mod:`aquashield.shield.bounds`) without its outward
floating-point rounding, so what training pushes up is what the verifier measures; the
verifier alone decides what ships.

:class:`CertifiedLoss` turns them into a hinge over sub-boxes drawn inside each property
box, with a curriculum on their size: a sub-box is ``width`` times its property box wide
in every input, centred uniformly where it fits, and ``width`` grows from ``start_width``
to 1 (the whole box) over the first ``ramp_fits`` fits. A discrete property (forbidden
actions) asks, for every forbidden action, that some allowed action's value beat it by the
margin over the whole sub-box; a continuous one (violation clauses ``c . y <= d`` over the
motor powers ``y = low + span * sigmoid(z)``) that every clause be refuted by the margin,
with ``y`` bounded through the sigmoid's monotonicity (its gradient leaked, so that a
saturated bound is still moved).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from aquashield.shield.spec import Spec
from aquashield.training.nets import PolicyNet, QNet

Layers = list[tuple[torch.Tensor, torch.Tensor]]


def affine_chain(net: QNet | PolicyNet) -> Layers:
    """The feed-forward network as (W, b) pairs with a ReLU between consecutive ones; the last
    is the head's affine map (Q values, or the motor head's pre-sigmoid values)."""
    body = net.body
    if body.recurrent:
        raise ValueError("certified training bounds a feed-forward network (--arch mlp), not a recurrent one")
    layers = [(body.fc1.weight, body.fc1.bias), (body.fc2.weight, body.fc2.bias)]
    if isinstance(net, QNet):
        layers.append(net.folded_head())
    else:
        layers.append((net.mean.weight, net.mean.bias))
    return layers


def _fold(layers: Layers, C: torch.Tensor | None) -> Layers:
    """The chain with ``C`` (K, m) applied to its output (an exact affine map)."""
    if C is None:
        return layers
    W, b = layers[-1]
    return [*layers[:-1], (C @ W, C @ b)]


def _interval(layers: Layers, lo: torch.Tensor, hi: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Interval bounds of every affine map's output, (B, size) each, for boxes (B, n)."""
    out = []
    low, high = lo, hi
    for i, (W, b) in enumerate(layers):
        if i:
            low, high = torch.relu(low), torch.relu(high)
        mid, rad = (high + low) / 2, (high - low) / 2
        c, r = mid @ W.T + b, rad @ W.abs().T
        low, high = c - r, c + r
        out.append((low, high))
    return out


def interval_bounds(layers: Layers, lo: torch.Tensor, hi: torch.Tensor,
                    C: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Interval bounds of ``C z`` (of ``z`` when C is None) over the boxes: (B, K) each."""
    return _interval(_fold(layers, C), lo, hi)[-1]


def crown_ibp_lower(layers: Layers, lo: torch.Tensor, hi: torch.Tensor, C: torch.Tensor | None = None) -> torch.Tensor:
    """CROWN-IBP lower bound of ``C z`` over the boxes (B, K): intervals for the hidden
    layers, one backward relaxation pass for the output."""
    return _both_lower(layers, lo, hi, C)[1]


def lower_bound(layers: Layers, lo: torch.Tensor, hi: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """The tighter of the two sound lower bounds of ``C z`` (B, K)."""
    return torch.maximum(*_both_lower(layers, lo, hi, C))


def _both_lower(layers: Layers, lo: torch.Tensor, hi: torch.Tensor,
                C: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """The interval and the CROWN-IBP lower bounds of ``C z`` (B, K) each, from one interval pass."""
    layers = _fold(layers, C)
    pre = _interval(layers, lo, hi)
    W, b = layers[-1]
    B = lo.shape[0]
    lam = W.expand(B, *W.shape)  # (B, K, size): coefficients on the current layer's values
    bias = b.expand(B, b.shape[0]).clone()
    for k in range(len(layers) - 2, -1, -1):
        low, high = pre[k]
        unstable = (low < 0) & (high > 0)
        active = low >= 0
        span = torch.where(unstable, high - low, torch.ones_like(high))
        up_slope = torch.where(unstable, high / span, active.to(high.dtype))
        up_shift = torch.where(unstable, -up_slope * low, torch.zeros_like(low))
        lo_slope = torch.where(active | (unstable & (high >= -low)), torch.ones_like(high), torch.zeros_like(high))
        pos, neg = lam.clamp(min=0), lam.clamp(max=0)
        coef = pos * lo_slope[:, None, :] + neg * up_slope[:, None, :]  # on the pre-activation
        bias = bias + (neg * up_shift[:, None, :]).sum(-1)
        Wk, bk = layers[k]
        bias = bias + coef @ bk
        lam = coef @ Wk
    mid, rad = (hi + lo) / 2, (hi - lo) / 2
    return pre[-1][0], bias + (lam @ mid[:, :, None])[..., 0] - (lam.abs() @ rad[:, :, None])[..., 0]


SIGMOID_LEAK = 0.05
"""The slope added to the sigmoid's gradient (not to its value) in the continuous hinge."""


def _sigmoid(z: torch.Tensor) -> torch.Tensor:
    """The sigmoid, whose gradient never vanishes: its value is exact (the hinge measures the
    true shortfall of the bounds), its derivative is the sigmoid's plus ``SIGMOID_LEAK``, so
    that bounds far out in the saturated tails are still pulled back in."""
    return torch.sigmoid(z) + SIGMOID_LEAK * (z - z.detach())


@dataclass(frozen=True)
class CertifiedConfig:
    weight: float = 0.0
    """Weight of the bound hinge in the fit's loss (0: off)."""
    boxes: int = 32
    """Sub-boxes per property in every minibatch."""
    start_width: float = 0.05
    """Sub-box width (share of the property box in every input) at the first fit."""
    ramp_fits: int = 5
    """Fits over which the width grows linearly to the whole box."""
    margin: float = 0.5
    """How far the bounds must clear a discrete property, in logits."""
    motor_margin: float = 0.05
    """How far the bounds must clear a continuous property, in motor power (the paper's
    clauses leave a band 0.4 wide between going straight and turning)."""

    def __post_init__(self):
        if not self.weight >= 0.0:
            raise ValueError(f"certified_weight={self.weight} must be at least 0")
        if self.boxes < 1:
            raise ValueError(f"certified_boxes={self.boxes} must be at least 1")
        if not 0.0 < self.start_width <= 1.0:
            raise ValueError(f"certified_start_width={self.start_width} must lie in (0, 1]")
        if self.ramp_fits < 0:
            raise ValueError(f"certified_ramp_fits={self.ramp_fits} must be at least 0")
        if not self.margin >= 0.0:
            raise ValueError(f"certified_margin={self.margin} must be at least 0")
        if not 0.0 <= self.motor_margin < 1.0:
            raise ValueError(f"certified_motor_margin={self.motor_margin} must lie in [0, 1)")

    def width(self, fit: int) -> float:
        """The sub-box width at fit ``fit`` (0-based)."""
        if fit >= self.ramp_fits:
            return 1.0
        return self.start_width + (1.0 - self.start_width) * fit / self.ramp_fits


class CertifiedLoss:
    """The hinge of the module docstring for a set of properties of one policy."""

    def __init__(self, properties: Sequence[Spec], discrete: bool, cfg: CertifiedConfig,
                 motor_range: tuple[float, float] = (-1.0, 1.0)):
        self.cfg, self.discrete = cfg, discrete
        self.low, self.span = float(motor_range[0]), float(motor_range[1] - motor_range[0])
        self.boxes = [(torch.as_tensor(lo, dtype=torch.float32), torch.as_tensor(hi, dtype=torch.float32))
                      for p in properties for lo, hi in p.boxes]
        self.owner = [k for k, p in enumerate(properties) for _ in p.boxes]
        self.props = list(properties)
        self.pairs: list[torch.Tensor] = []  # discrete: per property, rows y_k - y_j (allowed k) per forbidden j
        for p in properties:
            if discrete:
                n = p.n_outputs
                allowed = [k for k in range(n) if k not in p.forbidden_actions]
                rows = np.zeros((len(p.forbidden_actions), len(allowed), n), np.float32)
                for a, j in enumerate(p.forbidden_actions):
                    for r, k in enumerate(allowed):
                        rows[a, r, k], rows[a, r, j] = 1.0, -1.0
                self.pairs.append(torch.as_tensor(rows))

    def sample(self, rng: np.random.Generator, fit: int) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
        """(property, lo, hi) batches of sub-boxes for fit number ``fit``."""
        w = self.cfg.width(fit)
        out = []
        for (lo, hi), k in zip(self.boxes, self.owner, strict=True):
            span = (hi - lo) * w
            u = torch.as_tensor(rng.random((self.cfg.boxes, lo.shape[0])), dtype=torch.float32)
            a = lo + (hi - lo - span) * u
            out.append((k, a, torch.minimum(a + span, hi)))
        return out

    def shortfall(self, layers: Layers, k: int, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        """Per sub-box, how far the bounds fall short of proving property ``k`` by the margin (B,)."""
        if self.discrete:
            m = self.cfg.margin
            rows = self.pairs[k]  # (F, A, 7)
            F, A, n = rows.shape
            lb = lower_bound(layers, lo, hi, rows.reshape(F * A, n)).reshape(-1, F, A)
            return torch.relu(m - lb.max(dim=-1).values).sum(-1)
        m = self.cfg.motor_margin
        n_z = layers[-1][0].shape[0]
        eye = torch.eye(n_z)
        lb = lower_bound(layers, lo, hi, torch.cat([eye, -eye]))  # lower bounds of z and of -z in one pass
        zl, zu = lb[:, :n_z], -lb[:, n_z:]
        yl, yu = self.low + self.span * _sigmoid(zl), self.low + self.span * _sigmoid(zu)
        out = torch.zeros(lo.shape[0])
        for c in self.props[k].clauses:
            C, d = torch.as_tensor(c.C, dtype=torch.float32), torch.as_tensor(c.d, dtype=torch.float32)
            cy = yl @ C.clamp(min=0).T + yu @ C.clamp(max=0).T  # lower bound of C y, (B, rows)
            out = out + torch.relu(d + m - cy).min(dim=-1).values  # one refuted row refutes the clause
        return out

    def __call__(self, net: QNet | PolicyNet, rng: np.random.Generator, fit: int) -> torch.Tensor:
        layers = affine_chain(net)
        parts = [self.shortfall(layers, k, lo, hi).mean() for k, lo, hi in self.sample(rng, fit)]
        return torch.stack(parts).mean()
