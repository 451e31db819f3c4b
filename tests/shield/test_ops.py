"""Every operator class is sound on its own: ``evaluate()`` of dense samples of random boxes
lies inside its ``interval()``, its ``symbolic()`` bounds and the back-substituted bounds
through its ``backsub()``.

The cases are parametrised over the operator classes that :mod:`aquashield.shield.ops`
defines, so an operator added without a case here fails its test.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from aquashield.shield.bounds import backsub_values
from aquashield.shield.network import Network
from aquashield.shield.ops import (
    Affine,
    BoundsFrom,
    Box,
    Linear,
    Op,
    Product,
    Relu,
    Sigmoid,
    Slice,
    Tanh,
    gamma,
    operator_classes,
)

Inputs = list[tuple[str, int]]


def _affine(rng) -> list[tuple[Op, Inputs]]:
    w0, w1 = rng.normal(0, 1, (5, 4)), rng.normal(0, 1, (3, 3))
    return [(Affine("y", ("x0",), (w0,), rng.normal(0, 1, 5)), [("x0", 4)]),
            # an identity weight (summed exactly) beside a dense one, and a value read twice
            (Affine("y", ("x0", "x1"), (np.eye(3), w1), rng.normal(0, 1, 3)), [("x0", 3), ("x1", 3)]),
            (Affine("y", ("x0", "x0"), (w1, -np.eye(3)), np.zeros(3)), [("x0", 3)])]


def _elementwise(cls) -> Callable:
    def build(rng) -> list[tuple[Op, Inputs]]:
        return [(cls("y", "x0", 6), [("x0", 6)])]
    return build


def _product(rng) -> list[tuple[Op, Inputs]]:
    return [(Product("y", "x0", "x1", 5), [("x0", 5), ("x1", 5)]),
            (Product("y", "x0", "x0", 4), [("x0", 4)])]  # a square: one value on both sides


def _slice(rng) -> list[tuple[Op, Inputs]]:
    return [(Slice("y", "x0", 2, 6), [("x0", 8)]), (Slice("y", "x0", 0, 1), [("x0", 3)])]


CASES: dict[type[Op], Callable] = {
    Affine: _affine, Relu: _elementwise(Relu), Sigmoid: _elementwise(Sigmoid), Tanh: _elementwise(Tanh),
    Product: _product, Slice: _slice,
}
OPERATORS = operator_classes()


def random_boxes(rng, n_boxes: int, dim: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Boxes of three kinds in one batch: straddling 0, all above it, all below it; about
    a fifth of the widths are zero."""
    c = rng.uniform(-scale, scale, (n_boxes, dim))
    w = rng.uniform(0, scale, (n_boxes, dim)) * (rng.random((n_boxes, dim)) < 0.8)
    shift = np.where(np.arange(n_boxes) % 3 == 1, 1.0, np.where(np.arange(n_boxes) % 3 == 2, -1.0, 0.0))
    c = c + (shift * 2 * scale)[:, None]
    return c - w, c + w


def samples(rng, lo: np.ndarray, hi: np.ndarray, per_box: int = 256) -> np.ndarray:
    """(B, per_box, n) points of each box: its two corners, random vertices, uniform points."""
    B, n = lo.shape
    pts = np.clip(lo[:, None, :] + (hi - lo)[:, None, :] * rng.random((B, per_box, n)), lo[:, None], hi[:, None])
    pts[:, 1:32] = np.where(rng.random((B, 31, n)) < 0.5, lo[:, None], hi[:, None])  # vertices
    pts[:, 0], pts[:, 1] = lo, hi
    return pts


def split(x: np.ndarray, inputs: Inputs) -> dict[str, np.ndarray]:
    out, start = {}, 0
    for name, n in inputs:
        out[name] = x[..., start:start + n]
        start += n
    return out


def identity_linear(lo: np.ndarray, hi: np.ndarray, inputs: Inputs) -> dict[str, Linear]:
    """Each input as a linear function of the domain (its own coordinates), as the sweep starts."""
    B, n = lo.shape
    out, start = {}, 0
    for name, size in inputs:
        A = np.zeros((B, n, size))
        A[:, np.arange(start, start + size), np.arange(size)] = 1.0
        zero = np.zeros((B, size))
        out[name] = Linear(A, zero, A, zero, lo[:, start:start + size], hi[:, start:start + size])
        start += size
    return out


def check_operator(op: Op, inputs: Inputs, rng) -> None:
    n = sum(s for _, s in inputs)
    for scale in (0.05, 1.0, 4.0):
        lo, hi = random_boxes(rng, 24, n, scale)
        pts = samples(rng, lo, hi)  # (B, P, n)
        B, P, _ = pts.shape
        x = split(pts.reshape(B * P, n), inputs)
        y = op.evaluate([x[v] for v in op.inputs]).reshape(B, P, op.size)
        los, his = split(lo, inputs), split(hi, inputs)
        in_lo, in_hi = [los[v] for v in op.inputs], [his[v] for v in op.inputs]
        where = f"{type(op).__name__} at scale {scale}"

        # interval(): exact containment.
        il, iu = op.interval(in_lo, in_hi)
        assert il.shape == iu.shape == (B, op.size), f"{where}: interval shapes {il.shape}, {iu.shape}"
        assert (y >= il[:, None, :]).all() and (y <= iu[:, None, :]).all(), f"{where}: outside interval()"

        # symbolic(): the relaxation alone (no interval clip), concrete bounds exactly, and the
        # linear functions at the samples up to the rounding of evaluating them here.
        lin = identity_linear(lo, hi, inputs)
        clip = (np.full((B, op.size), -np.inf), np.full((B, op.size), np.inf))
        s = op.symbolic([lin[v] for v in op.inputs], Box(lo, hi), clip)
        assert s.Al.shape == s.Au.shape == (B, n, op.size), f"{where}: symbolic A shapes {s.Al.shape}"
        assert (y >= s.l[:, None, :]).all() and (y <= s.u[:, None, :]).all(), f"{where}: outside symbolic() l, u"
        for A, b, sign in ((s.Al, s.bl, 1.0), (s.Au, s.bu, -1.0)):
            val = np.einsum("bpj,bjk->bpk", pts, A) + b[:, None, :]
            slack = gamma(n + 2) * (np.einsum("bpj,bjk->bpk", np.abs(pts), np.abs(A)) + np.abs(b)[:, None, :])
            assert (sign * (y - val) >= -slack).all(), f"{where}: a symbolic() linear bound is violated"

        # backsub(): through the back-substitution sweep, with rows of both signs on the output.
        net = Network(inputs, [op], [op.output], {**dict(inputs), op.output: op.size})
        C = rng.normal(0, 1, (4, op.size))
        spec = net.with_output_map(C, np.zeros(4))
        bl, bu = backsub_values(spec, lo, hi)[spec.outputs[0]]
        z = spec.run(pts.reshape(B * P, n))[spec.outputs[0]].reshape(B, P, 4)
        assert (z >= bl[:, None, :]).all() and (z <= bu[:, None, :]).all(), f"{where}: outside backsub bounds"


@pytest.mark.parametrize("cls", OPERATORS, ids=lambda c: c.__name__)
def test_operator_is_sound(cls):
    if cls not in CASES:
        pytest.fail(f"operator {cls.__name__} has no soundness case; add one to CASES in {__name__}")
    rng = np.random.default_rng(sum(map(ord, cls.__name__)))
    for op, inputs in CASES[cls](rng):
        assert type(op) is cls
        check_operator(op, inputs, rng)


def test_cases_are_the_operators_and_declare_the_contract():
    assert set(CASES) == set(OPERATORS), f"cases for {set(CASES) - set(OPERATORS)} that are no operators"
    for cls in OPERATORS:
        assert isinstance(cls.bounds_from, BoundsFrom), f"{cls.__name__}.bounds_from"
        assert isinstance(cls.needs_input_bounds, bool), f"{cls.__name__}.needs_input_bounds"
