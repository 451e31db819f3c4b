"""The operators of the verifier's network IR: one class per operator, holding all its rules.

A :class:`~aquashield.shield.network.Network` is an ordered list of operators on flat
float64 vectors. Each operator is a frozen dataclass with ``output`` (the name of the
value it computes), ``inputs`` (the names of the values it reads, in order) and ``size``
(the length of its output), and implements the one contract of :class:`Op`; the sweeps
(:meth:`Network.run <aquashield.shield.network.Network.run>` and the three methods of
:mod:`aquashield.shield.bounds`) call these methods and never ask which operator they hold.
Adding an operator is adding one class here.

The contract. Every array has a leading batch axis B: one row per input box (or point),
and no rule mixes rows. ``x[k]``, ``lo[k]``, ``hi[k]``, ``s[k]`` belong to ``inputs[k]``,
whose size is ``d_k``; ``n`` is the size of the verification domain (all network inputs).

=============================================  ==============================================
``evaluate(x) -> y``                           the operator in float64: (B, d_k) -> (B, size)
``interval(lo, hi) -> (lo, hi)``               sound interval bounds (Moore), rounded outward:
                                               (B, d_k) -> (B, size)
``symbolic(s, box, clip) -> Linear``           forward linear bounds in the input ``x`` of the
                                               domain: :class:`Linear` of each input (A: (B, n,
                                               d_k)) -> of the output (A: (B, n, size));
                                               ``clip``: the output's interval bounds (B, size),
                                               intersected with the concrete bounds
``relax(lo, hi) -> Relaxation | None``         the linear relaxation the backward step uses,
                                               made once per box from the input bounds
                                               (B, d_k); None for exact linear maps
``backsub(L, lo, hi, relax) -> BackStep``      one back-substitution step: a lower bound of
                                               ``L . output`` (L: (B, K, size), K bounded
                                               functions per box) as coefficients on the inputs
                                               (B, K, d_k), a constant and its rounding error
                                               (B, K)
=============================================  ==============================================

Two class attributes say how the back-substitution sweep treats an operator:
``needs_input_bounds`` (its relaxation reads the concrete bounds of its inputs, so those
are worth tightening) and ``bounds_from`` (:class:`BoundsFrom`: where the sweep takes the
operator's own concrete bounds from).

Bounds are kept as (lo, hi) pairs, not centre and radius: the arithmetic below is the one
every shipped result and shield index was produced with, operation for operation, and a
centre/radius form rounds differently. Changing it is a separate, behaviour-changing step.

How the planned work extends the contract (none of it is implemented):

- Batched bounds over many sub-boxes in one array computation: already the leading axis
  B of every method; a caller stacks more sub-boxes into B. No rule reduces over axis 0,
  and a new one must not either.
- Back-substitution for wide layers in batches of neurons: ``backsub`` is linear in ``L``
  and treats its K rows independently, so the sweep may bound a wide layer's neurons
  K at a time (identity rows in chunks) and concatenate; operators need no change.
- Optimised ReLU lower slopes (alpha-CROWN): the lower slope is chosen in
  :meth:`Relu.relax` (today 0 or 1 by the adaptive rule); an optimised slope becomes a
  parameter of that method, ``relax(lo, hi, alpha)`` with alpha in [0, 1] for the unstable
  neurons, stored in the :class:`Relaxation` that :meth:`Activation.backsub` already
  applies. Slopes per bounded function (B, K, d) instead of per box (B, d) change only the
  ``[:, None, :]`` broadcast there; the forward ``symbolic`` rule keeps its own slope.

Floating point. Everything is float64. Every matrix product and sum is followed by an
a-priori bound of its rounding error, ``|fl(sum) - sum| <= gamma_n * sum(|terms|)`` with
``gamma_n = n u / (1 - n u)``, ``u = 2**-53`` (Higham, *Accuracy and Stability of Numerical
Algorithms*, 2nd ed., sec. 3.1); the bound is added outward to the lower and upper
results (coefficient errors are folded into the constant term over the box). The bound
of the bound is covered by using ``2 * gamma_n``. Transcendental functions (tanh, used
for sigmoid as well) are evaluated by libm with errors of a few ulp; their results are
widened by ``ACT_MARGIN`` and clipped to the function's range.
"""

from __future__ import annotations

import inspect
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from functools import cached_property
from typing import ClassVar

import numpy as np

U = 2.0 ** -53
U32 = 2.0 ** -24
ACT_MARGIN = 64 * U
"""Absolute widening of sigmoid/tanh values and relaxation lines (values are O(1))."""


def gamma(n: int, u: float = U) -> float:
    """Twice Higham's gamma_n: covers the rounding of n-term sums and of the bound itself
    (``u``: the unit roundoff, :data:`U` for float64, :data:`U32` for float32)."""
    return 2.0 * n * u / (1.0 - n * u)


_ULP = 2.0 ** -52
_TINY = 2.0 ** -1074


def down(x: np.ndarray) -> np.ndarray:
    """A float below each element by one or two units in the last place (infinities kept).

    ``|x| 2**-52`` is at least one ulp of ``x`` (exact, or within half the smallest
    subnormal, which ``2**-1074`` makes up), so the rounded difference lies below ``x``;
    ``fmin`` keeps ``-inf`` and ``inf`` where ``inf - inf`` is NaN. Five times faster than
    ``nextafter``."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.fmin(x - (np.abs(x) * _ULP + _TINY), x)


def up(x: np.ndarray) -> np.ndarray:
    """A float above each element by one or two units in the last place (see :func:`down`)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.fmax(x + (np.abs(x) * _ULP + _TINY), x)


def sigmoid(v: np.ndarray) -> np.ndarray:
    """Logistic function through tanh (one libm call, no overflow): any shape."""
    return 0.5 * (1.0 + np.tanh(0.5 * v))


def _vmax(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """max |v| over [lo, hi], (B, d) -> (B, 1, d), for folding coefficient errors."""
    return np.maximum(np.abs(lo), np.abs(hi))[:, None, :]


# ------------------------------------------------------------ the contract's types
@dataclass
class Linear:
    """Linear bounds of a value over the boxes: ``Al^T x + bl <= v <= Au^T x + bu``, and
    concrete bounds ``[l, u]``. Shapes: A (B, n_x, d), b and l, u (B, d)."""

    Al: np.ndarray
    bl: np.ndarray
    Au: np.ndarray
    bu: np.ndarray
    l: np.ndarray
    u: np.ndarray


class Box:
    """The input boxes of a symbolic sweep, lo and hi (B, n)."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray):
        self.lo, self.hi = lo, hi
        self.xmax = np.maximum(np.abs(lo), np.abs(hi))  # (B, n)
        self.n = lo.shape[1]

    def fold(self, coef_mag: np.ndarray) -> np.ndarray:
        """sum_j |coefficient error|_jk * max|x_j|: (B, n, d) -> (B, d)."""
        return np.einsum("bj,bjk->bk", self.xmax, coef_mag)

    def concretize(self, A: np.ndarray, b: np.ndarray, lower: bool) -> np.ndarray:
        """Sound min (``lower``) or max over the box of ``A^T x + b``: A (B, n, d), b (B, d) -> (B, d)."""
        ap, an = np.maximum(A, 0.0), np.minimum(A, 0.0)
        first, second = (self.lo, self.hi) if lower else (self.hi, self.lo)
        val = np.einsum("bj,bjk->bk", first, ap) + np.einsum("bj,bjk->bk", second, an) + b
        err = gamma(self.n + 1) * (self.fold(np.abs(A)) + np.abs(b))
        return down(val - err) if lower else up(val + err)


@dataclass
class Relaxation:
    """Linear bounds of an elementwise operator's output in terms of its input, per neuron
    (B, d): ``a_lo z + c_lo <= f(z) <= a_up z + c_up`` with float constants that are valid as stored."""

    a_lo: np.ndarray
    c_lo: np.ndarray
    a_up: np.ndarray
    c_up: np.ndarray


@dataclass
class BackStep:
    """One operator's back-substitution step for ``L . output``, L (B, K, size)::

        L . output >= sum_k coef[k] . inputs[k] + bias

    up to rounding, which ``bias_err + sum_k err[k]`` bounds (each (B, K); None: nothing).
    The sweep adds ``bias_err`` first, then, for each input in order, merges ``coef[k]`` into
    that input's coefficients and adds ``err[k]``: the order is part of the contract, so
    that the error sums round the same way whatever the operator."""

    coef: tuple[np.ndarray, ...]
    """(B, K, d_k) per input."""
    err: tuple[np.ndarray | None, ...]
    """(B, K) per input, or None."""
    bias: np.ndarray | None = None
    """(B, K)."""
    bias_err: np.ndarray | None = None
    """(B, K)."""


class BoundsFrom(Enum):
    """Where the back-substitution sweep takes an operator's concrete output bounds from."""

    FORWARD = "forward"
    """The forward symbolic bounds (intersected with the interval ones), as they are."""
    BACKSUB = "backsub"
    """The forward bounds, tightened by back-substitution when a consumer needs them (or
    the value is an output) and the operator is narrow enough."""
    INTERVAL = "interval"
    """``interval`` applied to the (tightened) bounds of the inputs."""


def _finish(box: Box, Al, bl, Au, bu, err_l, err_u, clip) -> Linear:
    bl, bu = down(bl - err_l), up(bu + err_u)
    l = np.maximum(box.concretize(Al, bl, True), clip[0])
    u = np.minimum(box.concretize(Au, bu, False), clip[1])
    return Linear(Al, bl, Au, bu, l, np.maximum(u, l))


def _scaled(box: Box, a: np.ndarray, A: np.ndarray, b: np.ndarray, c: np.ndarray):
    """a*(A^T x + b) + c elementwise per neuron, with its rounding error bound."""
    An = A * a[:, None, :]
    bn = a * b + c
    err = gamma(3) * (box.fold(np.abs(An)) + np.abs(a * b) + np.abs(c))
    return An, bn, err


def _pick(coef: np.ndarray, s: Linear, lower: bool) -> tuple[np.ndarray, np.ndarray]:
    """coef * v bounded from below (or above) by the matching side of v's bounds."""
    take_low = (coef >= 0.0) if lower else (coef < 0.0)
    A = np.where(take_low[:, None, :], s.Al, s.Au) * coef[:, None, :]
    b = np.where(take_low, s.bl, s.bu) * coef
    return A, b


# ------------------------------------------------------------------ the contract
class Op(ABC):
    """An operator of the network IR; see the module docstring for the contract.

    Concrete operators are frozen dataclasses with ``output: str``, ``inputs: tuple[str, ...]``
    and ``size: int`` (fields or properties)."""

    output: str
    inputs: tuple[str, ...]
    size: int

    needs_input_bounds: ClassVar[bool]
    """Its relaxation reads the concrete bounds of its inputs."""
    bounds_from: ClassVar[BoundsFrom]
    """Where the back-substitution sweep takes its concrete bounds from."""

    @abstractmethod
    def evaluate(self, x: Sequence[np.ndarray]) -> np.ndarray:
        """x[k] (B, d_k) -> (B, size)."""

    @abstractmethod
    def interval(self, lo: Sequence[np.ndarray], hi: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """lo[k], hi[k] (B, d_k) -> lo, hi (B, size)."""

    @abstractmethod
    def symbolic(self, s: Sequence[Linear], box: Box, clip: tuple[np.ndarray, np.ndarray]) -> Linear:
        """s[k]: A (B, n, d_k) -> A (B, n, size); clip: (B, size) each."""

    def relax(self, lo: Sequence[np.ndarray], hi: Sequence[np.ndarray]) -> Relaxation | None:
        """lo[k], hi[k] (B, d_k) -> the relaxation ``backsub`` uses; None for exact linear maps."""
        return None

    @abstractmethod
    def backsub(self, L: np.ndarray, lo: Sequence[np.ndarray], hi: Sequence[np.ndarray],
                relax: Relaxation | None) -> BackStep:
        """L (B, K, size), lo[k], hi[k] (B, d_k), ``relax`` from :meth:`relax` -> coef (B, K, d_k)."""


def operator_classes(base: type[Op] = Op) -> list[type[Op]]:
    """Every concrete operator class below ``base``, in definition order."""
    found: list[type[Op]] = []
    for sub in base.__subclasses__():
        for cls in (sub, *operator_classes(sub)):
            if not inspect.isabstract(cls) and cls not in found:
                found.append(cls)
    return found


# ------------------------------------------------------------------ affine maps
@dataclass(frozen=True)
class Affine(Op):
    """``out = sum_k weights[k] @ inputs[k] + bias``; weights[k] has shape (size, len(inputs[k]))."""

    output: str
    inputs: tuple[str, ...]
    weights: tuple[np.ndarray, ...]
    bias: np.ndarray

    needs_input_bounds: ClassVar[bool] = False
    bounds_from: ClassVar[BoundsFrom] = BoundsFrom.BACKSUB

    @property
    def size(self) -> int:
        return self.bias.shape[0]

    @cached_property
    def identity(self) -> tuple[bool, ...]:
        """Which weights are exact identity matrices (their products are skipped, exactly)."""
        return tuple(w.shape[0] == w.shape[1] and np.array_equal(w, np.eye(w.shape[0])) for w in self.weights)

    def evaluate(self, x: Sequence[np.ndarray]) -> np.ndarray:
        y = np.broadcast_to(self.bias, (x[0].shape[0], self.size)).copy()  # (B, size)
        for w, v in zip(self.weights, x, strict=True):
            y += v @ w.T  # (B, d_k) @ (d_k, size)
        return y

    def interval(self, lo: Sequence[np.ndarray], hi: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        out_lo = np.broadcast_to(self.bias, (lo[0].shape[0], self.size)).copy()  # (B, size)
        out_hi = out_lo.copy()
        mag = np.broadcast_to(np.abs(self.bias), out_lo.shape).copy()  # sum of |terms|, (B, size)
        n = 1
        for w, vlo, vhi, eye in zip(self.weights, lo, hi, self.identity, strict=True):
            if eye:
                out_lo += vlo
                out_hi += vhi
                mag += np.maximum(np.abs(vlo), np.abs(vhi))
                n += 1
                continue
            wp, wn = np.maximum(w, 0.0), np.minimum(w, 0.0)  # (size, d_k)
            out_lo += vlo @ wp.T + vhi @ wn.T
            out_hi += vhi @ wp.T + vlo @ wn.T
            mag += np.maximum(np.abs(vlo), np.abs(vhi)) @ np.abs(w).T
            n += w.shape[1]
        err = gamma(n + 1) * mag
        return down(out_lo - err), up(out_hi + err)

    def symbolic(self, s: Sequence[Linear], box: Box, clip: tuple[np.ndarray, np.ndarray]) -> Linear:
        B, n = box.lo.shape
        Al = np.zeros((B, n, self.size))  # (B, n, size)
        Au = np.zeros_like(Al)
        bl = np.broadcast_to(self.bias, (B, self.size)).copy()  # (B, size)
        bu = bl.copy()
        coef_mag = np.zeros((B, self.size))  # already folded over the box
        bias_mag = np.broadcast_to(np.abs(self.bias), (B, self.size)).copy()
        fan = 1
        for w, si, eye in zip(self.weights, s, self.identity, strict=True):
            if eye:
                Al += si.Al
                Au += si.Au
                bl += si.bl
                bu += si.bu
                coef_mag += box.fold(np.abs(si.Al)) + box.fold(np.abs(si.Au))
                bias_mag += np.abs(si.bl) + np.abs(si.bu)
                fan += 1
                continue
            wp, wn = np.maximum(w, 0.0).T, np.minimum(w, 0.0).T  # (d_k, size)
            Al += si.Al @ wp + si.Au @ wn
            Au += si.Au @ wp + si.Al @ wn
            bl += si.bl @ wp + si.bu @ wn
            bu += si.bu @ wp + si.bl @ wn
            fold_l, fold_u = box.fold(np.abs(si.Al)), box.fold(np.abs(si.Au))  # (B, d_k)
            coef_mag += fold_l @ np.abs(wp) + fold_u @ np.abs(wn) + fold_u @ np.abs(wp) + fold_l @ np.abs(wn)
            bias_mag += np.abs(si.bl) @ np.abs(w).T + np.abs(si.bu) @ np.abs(w).T
            fan += w.shape[1]
        err = gamma(fan + 1) * (coef_mag + bias_mag)
        return _finish(box, Al, bl, Au, bu, err, err, clip)

    def backsub(self, L: np.ndarray, lo: Sequence[np.ndarray], hi: Sequence[np.ndarray],
                relax: Relaxation | None) -> BackStep:
        absL = np.abs(L)  # (B, K, size)
        bias = L @ self.bias  # (B, K)
        bias_err = gamma(self.size + 2) * (absL @ np.abs(self.bias))
        coef: list[np.ndarray] = []
        err: list[np.ndarray | None] = []
        for w, vlo, vhi, eye in zip(self.weights, lo, hi, self.identity, strict=True):
            if eye:
                coef.append(L)  # L @ I = L exactly
                err.append(None)
                continue
            coef.append(L @ w)  # (B, K, size) @ (size, d_k)
            err.append(gamma(self.size + 2) * ((absL @ np.abs(w)) * _vmax(vlo, vhi)).sum(axis=2))
        return BackStep(tuple(coef), tuple(err), bias, bias_err)


# ------------------------------------------------------------- activations
@dataclass(frozen=True)
class Activation(Op):
    """An elementwise function of one vector; subclasses name the ONNX operator they implement."""

    output: str
    input: str
    size: int

    onnx_op: ClassVar[str]
    """The ONNX operator (op_type) the loader turns into this class."""
    needs_input_bounds: ClassVar[bool] = True
    bounds_from: ClassVar[BoundsFrom] = BoundsFrom.INTERVAL

    @property
    def inputs(self) -> tuple[str, ...]:
        return (self.input,)

    @abstractmethod
    def relax(self, lo: Sequence[np.ndarray], hi: Sequence[np.ndarray]) -> Relaxation:
        """lo[0], hi[0] (B, size) -> the relaxation's slopes and constants, (B, size) each."""

    def backsub(self, L: np.ndarray, lo: Sequence[np.ndarray], hi: Sequence[np.ndarray],
                relax: Relaxation | None) -> BackStep:
        if relax is None:
            raise ValueError(f"{type(self).__name__} {self.output}: backsub needs the relaxation from relax()")
        r = relax
        Lp, Ln = np.maximum(L, 0.0), np.minimum(L, 0.0)  # (B, K, size)
        c = Lp * r.a_lo[:, None, :] + Ln * r.a_up[:, None, :]
        t = Lp * r.c_lo[:, None, :] + Ln * r.c_up[:, None, :]
        err = gamma(self.size + 3) * ((np.abs(c) * _vmax(lo[0], hi[0])).sum(axis=2) + np.abs(t).sum(axis=2))
        return BackStep((c,), (err,), t.sum(axis=2))


def _relu_slopes(l: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which neurons are unstable, the upper (chord) slope and the adaptive lower slope, (B, d) each."""
    active, dead = l >= 0.0, u <= 0.0
    unstable = ~(active | dead)
    span = np.where(unstable, u - l, 1.0)
    lam = np.where(unstable, up(up(u / span)), np.where(active, 1.0, 0.0))
    # Lower: alpha * z with alpha = 1 where the neuron is active or mostly positive.
    alpha = np.where(active | (unstable & (u >= -l)), 1.0, 0.0)
    return unstable, lam, alpha


@dataclass(frozen=True)
class Relu(Activation):
    """``max(z, 0)``; triangle relaxation of unstable neurons, lower slope 0 or 1 (adaptive)."""

    onnx_op: ClassVar[str] = "Relu"

    def evaluate(self, x: Sequence[np.ndarray]) -> np.ndarray:
        return np.maximum(x[0], 0.0)  # (B, size)

    def interval(self, lo: Sequence[np.ndarray], hi: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        return np.maximum(lo[0], 0.0), np.maximum(hi[0], 0.0)  # (B, size) each

    def symbolic(self, s: Sequence[Linear], box: Box, clip: tuple[np.ndarray, np.ndarray]) -> Linear:
        s0 = s[0]
        l = s0.l  # (B, size)
        unstable, lam, alpha = _relu_slopes(l, s0.u)
        # Upper: lam * (z - l) on unstable neurons, z on active ones, 0 on dead ones.
        shift = np.where(unstable, -lam * l, 0.0)
        Au, bu, err_u = _scaled(box, lam, s0.Au, s0.bu, shift)
        Al = s0.Al * alpha[:, None, :]  # (B, n, size)
        bl = s0.bl * alpha
        return _finish(box, Al, bl, Au, bu, np.zeros_like(bl), err_u, clip)

    def relax(self, lo: Sequence[np.ndarray], hi: Sequence[np.ndarray]) -> Relaxation:
        l = lo[0]  # (B, size)
        unstable, lam, alpha = _relu_slopes(l, hi[0])
        c_up = np.where(unstable, up(-lam * l), 0.0)
        return Relaxation(alpha, np.zeros_like(l), lam, c_up)


@dataclass(frozen=True)
class SShape(Activation):
    """A smooth sigmoid-shaped function (convex below 0, concave above, bounded); DeepPoly
    relaxation: chord and tangent lines."""

    image: ClassVar[tuple[float, float]]
    """The function's range, to clip widened values to."""

    @staticmethod
    @abstractmethod
    def f(z: np.ndarray) -> np.ndarray:
        """The function, elementwise."""

    @staticmethod
    @abstractmethod
    def df(z: np.ndarray) -> np.ndarray:
        """Its derivative, elementwise."""

    def evaluate(self, x: Sequence[np.ndarray]) -> np.ndarray:
        return self.f(x[0])  # (B, size)

    def interval(self, lo: Sequence[np.ndarray], hi: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        a, b = self.image
        return np.maximum(self.f(lo[0]) - ACT_MARGIN, a), np.minimum(self.f(hi[0]) + ACT_MARGIN, b)

    def _lines(self, l: np.ndarray, u: np.ndarray) -> Relaxation:
        """DeepPoly linear bounds of f on [l, u], (B, size) each."""
        fl, fu = self.f(l), self.f(u)
        width = u - l
        flat = width < 1e-9
        chord = np.where(flat, 0.0, (fu - fl) / np.where(flat, 1.0, width))
        tangent = np.minimum(self.df(l), self.df(u))
        pos, neg = l >= 0.0, u <= 0.0
        a_lo = np.where(pos, chord, tangent)
        a_up = np.where(neg, chord, tangent)
        a_lo, a_up = np.where(flat, 0.0, a_lo), np.where(flat, 0.0, a_up)
        c_lo = fl - a_lo * l
        c_up = fu - a_up * u
        reach = np.maximum(np.abs(l), np.abs(u))
        c_lo = c_lo - ACT_MARGIN * (1.0 + np.abs(c_lo) + a_lo * reach)
        c_up = c_up + ACT_MARGIN * (1.0 + np.abs(c_up) + a_up * reach)
        return Relaxation(a_lo, c_lo, a_up, c_up)

    def symbolic(self, s: Sequence[Linear], box: Box, clip: tuple[np.ndarray, np.ndarray]) -> Linear:
        s0 = s[0]
        r = self._lines(s0.l, s0.u)
        Al, bl, err_l = _scaled(box, r.a_lo, s0.Al, s0.bl, r.c_lo)  # (B, n, size), (B, size)
        Au, bu, err_u = _scaled(box, r.a_up, s0.Au, s0.bu, r.c_up)
        return _finish(box, Al, bl, Au, bu, err_l, err_u, clip)

    def relax(self, lo: Sequence[np.ndarray], hi: Sequence[np.ndarray]) -> Relaxation:
        return self._lines(lo[0], hi[0])


@dataclass(frozen=True)
class Sigmoid(SShape):
    """``1 / (1 + exp(-z))``, computed as ``(1 + tanh(z / 2)) / 2``."""

    onnx_op: ClassVar[str] = "Sigmoid"
    image: ClassVar[tuple[float, float]] = (0.0, 1.0)

    @staticmethod
    def f(z: np.ndarray) -> np.ndarray:
        return sigmoid(z)

    @staticmethod
    def df(z: np.ndarray) -> np.ndarray:
        t = sigmoid(z)
        return t * (1.0 - t)


@dataclass(frozen=True)
class Tanh(SShape):
    """``tanh(z)``."""

    onnx_op: ClassVar[str] = "Tanh"
    image: ClassVar[tuple[float, float]] = (-1.0, 1.0)

    @staticmethod
    def f(z: np.ndarray) -> np.ndarray:
        return np.tanh(z)

    @staticmethod
    def df(z: np.ndarray) -> np.ndarray:
        t = np.tanh(z)
        return 1.0 - t * t


# ------------------------------------------------------------------ products
@dataclass(frozen=True)
class Product(Op):
    """Elementwise product of two variable vectors of equal size (LSTM cell update);
    McCormick planes ``z >= ly x + lx y - lx ly`` and ``z <= uy x + lx y - lx uy``."""

    output: str
    left: str
    right: str
    size: int

    needs_input_bounds: ClassVar[bool] = True
    bounds_from: ClassVar[BoundsFrom] = BoundsFrom.FORWARD

    @property
    def inputs(self) -> tuple[str, ...]:
        return (self.left, self.right)

    def evaluate(self, x: Sequence[np.ndarray]) -> np.ndarray:
        return x[0] * x[1]  # (B, size)

    def interval(self, lo: Sequence[np.ndarray], hi: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        a, b = (lo[0], hi[0]), (lo[1], hi[1])
        p = np.stack([a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]])  # (4, B, size)
        return down(p.min(axis=0)), up(p.max(axis=0))

    def symbolic(self, s: Sequence[Linear], box: Box, clip: tuple[np.ndarray, np.ndarray]) -> Linear:
        x, y = s
        # McCormick: (x - lx)(y - ly) >= 0 and (x - lx)(uy - y) >= 0.
        ax, bx = _pick(y.l, x, True)  # (B, n, size), (B, size)
        ay, by = _pick(x.l, y, True)
        Al, bl = ax + ay, bx + by - x.l * y.l
        cx, dx = _pick(y.u, x, False)
        cy, dy = _pick(x.l, y, False)
        Au, bu = cx + cy, dx + dy - x.l * y.u
        err_l = gamma(4) * (box.fold(np.abs(ax) + np.abs(ay)) + np.abs(bx) + np.abs(by) + np.abs(x.l * y.l))
        err_u = gamma(4) * (box.fold(np.abs(cx) + np.abs(cy)) + np.abs(dx) + np.abs(dy) + np.abs(x.l * y.u))
        return _finish(box, Al, bl, Au, bu, err_l, err_u, clip)

    def backsub(self, L: np.ndarray, lo: Sequence[np.ndarray], hi: Sequence[np.ndarray],
                relax: Relaxation | None) -> BackStep:
        lx, ly, uy = lo[0], lo[1], hi[1]  # (B, size)
        Lp, Ln = np.maximum(L, 0.0), np.minimum(L, 0.0)  # (B, K, size)
        cx = Lp * ly[:, None, :] + Ln * uy[:, None, :]
        cy = L * lx[:, None, :]
        t = -(Lp * (lx * ly)[:, None, :] + Ln * (lx * uy)[:, None, :])
        err = gamma(self.size + 4) * ((np.abs(cx) * _vmax(lo[0], hi[0])).sum(axis=2)
                                      + (np.abs(cy) * _vmax(lo[1], hi[1])).sum(axis=2) + 2 * np.abs(t).sum(axis=2))
        return BackStep((cx, cy), (None, err), t.sum(axis=2))


# ------------------------------------------------------------------ slices
@dataclass(frozen=True)
class Slice(Op):
    """``out = input[start:stop]``."""

    output: str
    input: str
    start: int
    stop: int

    needs_input_bounds: ClassVar[bool] = False
    bounds_from: ClassVar[BoundsFrom] = BoundsFrom.INTERVAL

    @property
    def size(self) -> int:
        return self.stop - self.start

    @property
    def inputs(self) -> tuple[str, ...]:
        return (self.input,)

    def evaluate(self, x: Sequence[np.ndarray]) -> np.ndarray:
        return x[0][:, self.start:self.stop]  # (B, d) -> (B, size)

    def interval(self, lo: Sequence[np.ndarray], hi: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        return lo[0][:, self.start:self.stop], hi[0][:, self.start:self.stop]

    def symbolic(self, s: Sequence[Linear], box: Box, clip: tuple[np.ndarray, np.ndarray]) -> Linear:
        s0, sl = s[0], slice(self.start, self.stop)
        return Linear(s0.Al[:, :, sl], s0.bl[:, sl], s0.Au[:, :, sl], s0.bu[:, sl], s0.l[:, sl], s0.u[:, sl])

    def backsub(self, L: np.ndarray, lo: Sequence[np.ndarray], hi: Sequence[np.ndarray],
                relax: Relaxation | None) -> BackStep:
        B, K = L.shape[:2]
        full = np.zeros((B, K, lo[0].shape[1]))  # (B, K, d)
        full[:, :, self.start:self.stop] = L
        return BackStep((full,), (None,))
