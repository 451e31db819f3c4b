"""Sound output bounds of a :class:`~aquashield.shield.network.Network` over batches of input boxes.

One contract for every method: ``propagate(net, lo, hi) -> (lo_out, hi_out)`` for boxes
``lo, hi`` of shape (B, n) and the network's first output (:func:`interval_bounds`,
:func:`symbolic_bounds`, :func:`backsub_bounds`; the verifier's ``symbolic`` method is the
last one).

- :func:`interval_bounds` - interval arithmetic (Moore): each value is an interval.
- :func:`symbolic_bounds` - symbolic linear relaxation (Neurify / DeepPoly style, forward):
  each value ``v`` carries linear functions of the input ``A_l x + b_l <= v <= A_u x + b_u``,
  with the triangle relaxation of unstable ReLUs (lower slope chosen adaptively), the
  DeepPoly relaxation of sigmoid and tanh, and McCormick planes for products; its
  concrete bounds are intersected with the interval ones.
- :func:`backsub_bounds` - the symbolic bounds, with the inputs of activations and products
  and the outputs tightened by back-substitution (DeepPoly / CROWN style, backward).

This module holds the sweeps only: the order of the operators, which values to keep, to
tighten and to free, and the accumulation of a back-substitution. Every rule of an
operator (its interval, forward-linear and backward-linear relaxations) is a method of
its class in :mod:`aquashield.shield.ops`, which also describes the contract, the
floating-point rounding bounds and how batched boxes, batches of neurons and optimised
ReLU slopes extend it.
"""

from __future__ import annotations

import numpy as np

from aquashield.shield.network import Network
from aquashield.shield.ops import ACT_MARGIN, BoundsFrom, Box, Linear, Relaxation, U, down, gamma, up

__all__ = ["ACT_MARGIN", "Linear", "U", "backsub_bounds", "backsub_values", "down", "gamma", "interval_bounds",
           "interval_values", "symbolic_bounds", "symbolic_values", "up"]


def _check_box(lo: np.ndarray, hi: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.atleast_2d(np.asarray(lo, np.float64)), np.atleast_2d(np.asarray(hi, np.float64))
    if lo.shape != hi.shape or lo.shape[1] != n:
        raise ValueError(f"boxes lo.shape={lo.shape}, hi.shape={hi.shape}; expected (B, {n}) both")
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or (lo > hi).any():
        raise ValueError("boxes must be finite with lo <= hi in every dimension")
    return lo, hi


def _last_use(net: Network) -> dict[str, int]:
    last: dict[str, int] = {}
    for i, op in enumerate(net.ops):
        for name in op.inputs:
            last[name] = i
    for name in net.outputs:
        last[name] = len(net.ops)
    return last


# -------------------------------------------------------------- interval arithmetic
def interval_values(net: Network, lo: np.ndarray, hi: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Interval bounds of every value of the network, (B, size) each."""
    lo, hi = _check_box(lo, hi, net.input_size)
    vals: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    start = 0
    for name, n in net.inputs:
        vals[name] = (lo[:, start:start + n], hi[:, start:start + n])
        start += n
    for op in net.ops:
        vals[op.output] = op.interval([vals[v][0] for v in op.inputs], [vals[v][1] for v in op.inputs])
    return vals


def interval_bounds(net: Network, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interval-arithmetic bounds of the first output, (B, m) each."""
    return interval_values(net, lo, hi)[net.outputs[0]]


# ------------------------------------------------------------ symbolic relaxation
def symbolic_values(net: Network, lo: np.ndarray, hi: np.ndarray, keep: set[str] | None = None,
                    bounds_out: dict | None = None) -> dict[str, Linear]:
    """Symbolic bounds of the outputs (and of ``keep``); intermediates are freed early.
    ``bounds_out``, when given, receives the concrete bounds (l, u) of every value."""
    lo, hi = _check_box(lo, hi, net.input_size)
    ibp = interval_values(net, lo, hi)
    box = Box(lo, hi)
    B, n = lo.shape
    syms: dict[str, Linear] = {}
    start = 0
    for name, size in net.inputs:
        A = np.zeros((B, n, size))  # (B, n, size): the input's own coordinates
        A[:, np.arange(start, start + size), np.arange(size)] = 1.0
        zero = np.zeros((B, size))
        syms[name] = Linear(A, zero, A, zero, lo[:, start:start + size], hi[:, start:start + size])
        start += size
    last = _last_use(net)
    keep = set(keep or ()) | set(net.outputs)
    for i, op in enumerate(net.ops):
        syms[op.output] = op.symbolic([syms[v] for v in op.inputs], box, ibp[op.output])
        if bounds_out is not None:
            bounds_out[op.output] = (syms[op.output].l, syms[op.output].u)
        for name in op.inputs:
            if last.get(name, -1) <= i and name not in keep:
                syms.pop(name, None)
    return syms


def symbolic_bounds(net: Network, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Symbolic-relaxation bounds of the first output, (B, m) each."""
    s = symbolic_values(net, lo, hi)[net.outputs[0]]
    return s.l, s.u


# ------------------------------------------------------------- back-substitution
def _backward_lower(net: Network, upto: int, name: str, lam: np.ndarray, conc: dict, relax: dict[str, Relaxation],
                    box: Box) -> np.ndarray:
    """Sound lower bound of ``lam . v_name`` (lam: (B, K, d)) by substituting the relaxations
    of ops ``upto-1 .. 0`` back to the input box. (B, K)."""
    B, K = lam.shape[:2]
    coef: dict[str, np.ndarray] = {name: lam}
    bias = np.zeros((B, K))
    err = np.zeros((B, K))

    def vmax(v: str) -> np.ndarray:  # (B, 1, d) magnitudes for folding coefficient errors
        lo_, hi_ = conc[v]
        return np.maximum(np.abs(lo_), np.abs(hi_))[:, None, :]

    def add(v: str, c: np.ndarray) -> None:
        if v in coef:  # a value with several consumers: the sum of their coefficients rounds once more
            total = coef[v] + c
            np.add(err, gamma(2) * (np.abs(total) * vmax(v)).sum(axis=2), out=err)
            coef[v] = total
        else:
            coef[v] = c

    for i in range(upto - 1, -1, -1):
        op = net.ops[i]
        L = coef.pop(op.output, None)
        if L is None:
            continue
        step = op.backsub(L, [conc[v][0] for v in op.inputs], [conc[v][1] for v in op.inputs],
                          relax.get(op.output))
        if step.bias is not None:
            bias += step.bias
        if step.bias_err is not None:
            err += step.bias_err
        for v, c, e in zip(op.inputs, step.coef, step.err, strict=True):
            add(v, c)
            if e is not None:
                err += e
    value = bias.copy()
    start = 0
    for v, n in net.inputs:
        c = coef.pop(v, None)
        if c is not None:
            lo, hi = box.lo[:, None, start:start + n], box.hi[:, None, start:start + n]
            value += (np.maximum(c, 0.0) * lo + np.minimum(c, 0.0) * hi).sum(axis=2)
            err += gamma(n + 2) * (np.abs(c) * np.maximum(np.abs(lo), np.abs(hi))).sum(axis=2)
        start += n
    if coef:
        raise RuntimeError(f"back-substitution left values {sorted(coef)} unresolved")  # pragma: no cover
    err += gamma(4) * (np.abs(bias) + np.abs(value))
    return down(value - err)


def backsub_values(net: Network, lo: np.ndarray, hi: np.ndarray, refine_max: int = 64,
                   forward_out: dict | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Concrete bounds of every value: interval and forward-symbolic bounds, refined by
    back-substitution (DeepPoly / CROWN style) for the inputs of activations and products
    with at most ``refine_max`` neurons, and for the outputs. ``forward_out`` receives the
    forward symbolic bounds (:class:`Linear`) of the outputs."""
    lo, hi = _check_box(lo, hi, net.input_size)
    box = Box(lo, hi)
    conc: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    fwd = symbolic_values(net, lo, hi, bounds_out=conc)  # already intersected with intervals
    if forward_out is not None:
        forward_out.update({k: fwd[k] for k in net.outputs})
    start = 0
    for v, n in net.inputs:
        conc[v] = (lo[:, start:start + n], hi[:, start:start + n])
        start += n
    consumers: dict[str, list] = {}
    for op in net.ops:
        for v in op.inputs:
            consumers.setdefault(v, []).append(op)
    relax: dict[str, Relaxation] = {}
    B = lo.shape[0]
    for i, op in enumerate(net.ops):
        name = op.output
        needed = name in net.outputs or any(c.needs_input_bounds for c in consumers.get(name, ()))
        if op.bounds_from is BoundsFrom.BACKSUB and needed and (op.size <= refine_max or name in net.outputs):
            eye = np.broadcast_to(np.eye(op.size), (B, op.size, op.size))  # (B, K = size, size)
            lower = _backward_lower(net, i + 1, name, eye, conc, relax, box)
            upper = -_backward_lower(net, i + 1, name, -eye, conc, relax, box)
            l0, u0 = conc[name]
            conc[name] = (np.maximum(l0, lower), np.maximum(np.minimum(u0, upper), np.maximum(l0, lower)))
        in_lo, in_hi = [conc[v][0] for v in op.inputs], [conc[v][1] for v in op.inputs]
        r = op.relax(in_lo, in_hi)
        if r is not None:
            relax[name] = r
        if op.bounds_from is BoundsFrom.INTERVAL:
            conc[name] = op.interval(in_lo, in_hi)
    return conc


def backsub_bounds(net: Network, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Back-substitution bounds of the first output, (B, m) each."""
    return backsub_values(net, lo, hi)[net.outputs[0]]
