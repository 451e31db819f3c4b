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

from dataclasses import dataclass

import numpy as np

from aquashield.shield.network import Activation, Affine, Network, Product, Slice, _sigmoid

U = 2.0 ** -53
ACT_MARGIN = 64 * U
"""Absolute widening of sigmoid/tanh values and relaxation lines (values are O(1))."""


def gamma(n: int) -> float:
    """Twice Higham's gamma_n: covers the rounding of n-term sums and of the bound itself."""
    return 2.0 * n * U / (1.0 - n * U)


def down(x: np.ndarray) -> np.ndarray:
    return np.nextafter(x, -np.inf)


def up(x: np.ndarray) -> np.ndarray:
    return np.nextafter(x, np.inf)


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
def _act_interval(kind: str, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if kind == "relu":
        return np.maximum(lo, 0.0), np.maximum(hi, 0.0)
    f, (a, b) = (np.tanh, (-1.0, 1.0)) if kind == "tanh" else (_sigmoid, (0.0, 1.0))
    return np.maximum(f(lo) - ACT_MARGIN, a), np.minimum(f(hi) + ACT_MARGIN, b)


def _affine_interval(op: Affine, vals: dict) -> tuple[np.ndarray, np.ndarray]:
    lo = np.broadcast_to(op.bias, (next(iter(vals.values()))[0].shape[0], op.size)).copy()
    hi = lo.copy()
    mag = np.broadcast_to(np.abs(op.bias), lo.shape).copy()
    n = 1
    for w, name, eye in zip(op.weights, op.inputs, op.identity, strict=True):
        vlo, vhi = vals[name]
        if eye:
            lo += vlo
            hi += vhi
            mag += np.maximum(np.abs(vlo), np.abs(vhi))
            n += 1
            continue
        wp, wn = np.maximum(w, 0.0), np.minimum(w, 0.0)
        lo += vlo @ wp.T + vhi @ wn.T
        hi += vhi @ wp.T + vlo @ wn.T
        mag += np.maximum(np.abs(vlo), np.abs(vhi)) @ np.abs(w).T
        n += w.shape[1]
    err = gamma(n + 1) * mag
    return down(lo - err), up(hi + err)


def _product_interval(a: tuple, b: tuple) -> tuple[np.ndarray, np.ndarray]:
    p = np.stack([a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]])
    return down(p.min(axis=0)), up(p.max(axis=0))


def interval_values(net: Network, lo: np.ndarray, hi: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Interval bounds of every value of the network."""
    lo, hi = _check_box(lo, hi, net.input_size)
    vals: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    start = 0
    for name, n in net.inputs:
        vals[name] = (lo[:, start:start + n], hi[:, start:start + n])
        start += n
    for op in net.ops:
        if isinstance(op, Affine):
            vals[op.output] = _affine_interval(op, vals)
        elif isinstance(op, Activation):
            vals[op.output] = _act_interval(op.kind, *vals[op.input])
        elif isinstance(op, Product):
            vals[op.output] = _product_interval(vals[op.left], vals[op.right])
        else:
            vlo, vhi = vals[op.input]
            vals[op.output] = (vlo[:, op.start:op.stop], vhi[:, op.start:op.stop])
    return vals


def interval_bounds(net: Network, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interval-arithmetic bounds of the first output, (B, m) each."""
    return interval_values(net, lo, hi)[net.outputs[0]]


# ------------------------------------------------------------ symbolic relaxation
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


class _Box:
    def __init__(self, lo: np.ndarray, hi: np.ndarray):
        self.lo, self.hi = lo, hi
        self.xmax = np.maximum(np.abs(lo), np.abs(hi))  # (B, n)
        self.n = lo.shape[1]

    def fold(self, coef_mag: np.ndarray) -> np.ndarray:
        """sum_j |coefficient error|_jk * max|x_j|: (B, n, d) -> (B, d)."""
        return np.einsum("bj,bjk->bk", self.xmax, coef_mag)

    def concretize(self, A: np.ndarray, b: np.ndarray, lower: bool) -> np.ndarray:
        ap, an = np.maximum(A, 0.0), np.minimum(A, 0.0)
        first, second = (self.lo, self.hi) if lower else (self.hi, self.lo)
        val = np.einsum("bj,bjk->bk", first, ap) + np.einsum("bj,bjk->bk", second, an) + b
        err = gamma(self.n + 1) * (self.fold(np.abs(A)) + np.abs(b))
        return down(val - err) if lower else up(val + err)


def _finish(box: _Box, Al, bl, Au, bu, err_l, err_u, ibp) -> Linear:
    bl, bu = down(bl - err_l), up(bu + err_u)
    l = np.maximum(box.concretize(Al, bl, True), ibp[0])
    u = np.minimum(box.concretize(Au, bu, False), ibp[1])
    return Linear(Al, bl, Au, bu, l, np.maximum(u, l))


def _affine_sym(op: Affine, syms: dict[str, Linear], box: _Box, ibp) -> Linear:
    B, n = box.lo.shape
    Al = np.zeros((B, n, op.size))
    Au = np.zeros_like(Al)
    bl = np.broadcast_to(op.bias, (B, op.size)).copy()
    bu = bl.copy()
    coef_mag = np.zeros((B, op.size))  # already folded over the box
    bias_mag = np.broadcast_to(np.abs(op.bias), (B, op.size)).copy()
    fan = 1
    for w, name, eye in zip(op.weights, op.inputs, op.identity, strict=True):
        s = syms[name]
        if eye:
            Al += s.Al
            Au += s.Au
            bl += s.bl
            bu += s.bu
            coef_mag += box.fold(np.abs(s.Al)) + box.fold(np.abs(s.Au))
            bias_mag += np.abs(s.bl) + np.abs(s.bu)
            fan += 1
            continue
        wp, wn = np.maximum(w, 0.0).T, np.minimum(w, 0.0).T  # (d_in, d_out)
        Al += s.Al @ wp + s.Au @ wn
        Au += s.Au @ wp + s.Al @ wn
        bl += s.bl @ wp + s.bu @ wn
        bu += s.bu @ wp + s.bl @ wn
        fold_l, fold_u = box.fold(np.abs(s.Al)), box.fold(np.abs(s.Au))
        coef_mag += fold_l @ np.abs(wp) + fold_u @ np.abs(wn) + fold_u @ np.abs(wp) + fold_l @ np.abs(wn)
        bias_mag += np.abs(s.bl) @ np.abs(w).T + np.abs(s.bu) @ np.abs(w).T
        fan += w.shape[1]
    err = gamma(fan + 1) * (coef_mag + bias_mag)
    return _finish(box, Al, bl, Au, bu, err, err, ibp)


def _scaled(box: _Box, a: np.ndarray, A: np.ndarray, b: np.ndarray, c: np.ndarray):
    """a*(A^T x + b) + c elementwise per neuron, with its rounding error bound."""
    An = A * a[:, None, :]
    bn = a * b + c
    err = gamma(3) * (box.fold(np.abs(An)) + np.abs(a * b) + np.abs(c))
    return An, bn, err


def _relu_sym(s: Linear, box: _Box, ibp) -> Linear:
    l, u = s.l, s.u
    active, dead = l >= 0.0, u <= 0.0
    unstable = ~(active | dead)
    span = np.where(unstable, u - l, 1.0)
    lam = np.where(unstable, up(up(u / span)), np.where(active, 1.0, 0.0))
    # Upper: lam * (z - l) on unstable neurons, z on active ones, 0 on dead ones.
    shift = np.where(unstable, -lam * l, 0.0)
    Au, bu, err_u = _scaled(box, lam, s.Au, s.bu, shift)
    # Lower: alpha * z with alpha = 1 where the neuron is active or mostly positive.
    alpha = np.where(active | (unstable & (u >= -l)), 1.0, 0.0)
    Al = s.Al * alpha[:, None, :]
    bl = s.bl * alpha
    return _finish(box, Al, bl, Au, bu, np.zeros_like(bl), err_u, ibp)


def _sshape_lines(kind: str, l: np.ndarray, u: np.ndarray):
    """DeepPoly linear bounds (a_lo, c_lo), (a_up, c_up) of sigmoid / tanh on [l, u]."""
    f = np.tanh if kind == "tanh" else _sigmoid

    def df(z: np.ndarray) -> np.ndarray:
        t = np.tanh(z) if kind == "tanh" else _sigmoid(z)
        return 1.0 - t * t if kind == "tanh" else t * (1.0 - t)

    fl, fu = f(l), f(u)
    width = u - l
    flat = width < 1e-9
    chord = np.where(flat, 0.0, (fu - fl) / np.where(flat, 1.0, width))
    tangent = np.minimum(df(l), df(u))
    pos, neg = l >= 0.0, u <= 0.0
    a_lo = np.where(pos, chord, tangent)
    a_up = np.where(neg, chord, tangent)
    a_lo, a_up = np.where(flat, 0.0, a_lo), np.where(flat, 0.0, a_up)
    c_lo = fl - a_lo * l
    c_up = fu - a_up * u
    reach = np.maximum(np.abs(l), np.abs(u))
    c_lo = c_lo - ACT_MARGIN * (1.0 + np.abs(c_lo) + a_lo * reach)
    c_up = c_up + ACT_MARGIN * (1.0 + np.abs(c_up) + a_up * reach)
    return a_lo, c_lo, a_up, c_up


def _sshape_sym(kind: str, s: Linear, box: _Box, ibp) -> Linear:
    a_lo, c_lo, a_up, c_up = _sshape_lines(kind, s.l, s.u)
    Al, bl, err_l = _scaled(box, a_lo, s.Al, s.bl, c_lo)
    Au, bu, err_u = _scaled(box, a_up, s.Au, s.bu, c_up)
    return _finish(box, Al, bl, Au, bu, err_l, err_u, ibp)


def _pick(coef: np.ndarray, s: Linear, lower: bool) -> tuple[np.ndarray, np.ndarray]:
    """coef * v bounded from below (or above) by the matching side of v's bounds."""
    take_low = (coef >= 0.0) if lower else (coef < 0.0)
    A = np.where(take_low[:, None, :], s.Al, s.Au) * coef[:, None, :]
    b = np.where(take_low, s.bl, s.bu) * coef
    return A, b


def _product_sym(x: Linear, y: Linear, box: _Box, ibp) -> Linear:
    # McCormick: (x - lx)(y - ly) >= 0 and (x - lx)(uy - y) >= 0.
    ax, bx = _pick(y.l, x, True)
    ay, by = _pick(x.l, y, True)
    Al, bl = ax + ay, bx + by - x.l * y.l
    cx, dx = _pick(y.u, x, False)
    cy, dy = _pick(x.l, y, False)
    Au, bu = cx + cy, dx + dy - x.l * y.u
    err_l = gamma(4) * (box.fold(np.abs(ax) + np.abs(ay)) + np.abs(bx) + np.abs(by) + np.abs(x.l * y.l))
    err_u = gamma(4) * (box.fold(np.abs(cx) + np.abs(cy)) + np.abs(dx) + np.abs(dy) + np.abs(x.l * y.u))
    return _finish(box, Al, bl, Au, bu, err_l, err_u, ibp)


def symbolic_values(net: Network, lo: np.ndarray, hi: np.ndarray, keep: set[str] | None = None,
                    bounds_out: dict | None = None) -> dict[str, Linear]:
    """Symbolic bounds of the outputs (and of ``keep``); intermediates are freed early.
    ``bounds_out``, when given, receives the concrete bounds (l, u) of every value."""
    lo, hi = _check_box(lo, hi, net.input_size)
    ibp = interval_values(net, lo, hi)
    box = _Box(lo, hi)
    B, n = lo.shape
    syms: dict[str, Linear] = {}
    start = 0
    for name, size in net.inputs:
        A = np.zeros((B, n, size))
        A[:, np.arange(start, start + size), np.arange(size)] = 1.0
        zero = np.zeros((B, size))
        syms[name] = Linear(A, zero, A, zero, lo[:, start:start + size], hi[:, start:start + size])
        start += size
    last = _last_use(net)
    keep = set(keep or ()) | set(net.outputs)
    for i, op in enumerate(net.ops):
        if isinstance(op, Affine):
            syms[op.output] = _affine_sym(op, syms, box, ibp[op.output])
        elif isinstance(op, Activation):
            s = syms[op.input]
            if op.kind == "relu":
                syms[op.output] = _relu_sym(s, box, ibp[op.output])
            else:
                syms[op.output] = _sshape_sym(op.kind, s, box, ibp[op.output])
        elif isinstance(op, Product):
            syms[op.output] = _product_sym(syms[op.left], syms[op.right], box, ibp[op.output])
        else:
            s = syms[op.input]
            sl = slice(op.start, op.stop)
            syms[op.output] = Linear(s.Al[:, :, sl], s.bl[:, sl], s.Au[:, :, sl], s.bu[:, sl], s.l[:, sl],
                                     s.u[:, sl])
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
@dataclass
class _Relax:
    """Linear bounds of an activation's output in terms of its input, per neuron (B, d):
    ``a_lo z + c_lo <= f(z) <= a_up z + c_up`` with float constants that are valid as stored."""

    a_lo: np.ndarray
    c_lo: np.ndarray
    a_up: np.ndarray
    c_up: np.ndarray


def _relu_relax(l: np.ndarray, u: np.ndarray) -> _Relax:
    active, dead = l >= 0.0, u <= 0.0
    unstable = ~(active | dead)
    span = np.where(unstable, u - l, 1.0)
    lam = np.where(unstable, up(up(u / span)), np.where(active, 1.0, 0.0))
    c_up = np.where(unstable, up(-lam * l), 0.0)
    a_lo = np.where(active | (unstable & (u >= -l)), 1.0, 0.0)
    return _Relax(a_lo, np.zeros_like(l), lam, c_up)


def _backward_lower(net: Network, upto: int, name: str, lam: np.ndarray, conc: dict, relax: dict,
                    box: _Box) -> np.ndarray:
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
        absL = np.abs(L)
        if isinstance(op, Affine):
            bias += L @ op.bias
            err += gamma(op.size + 2) * (absL @ np.abs(op.bias))
            for w, v, eye in zip(op.weights, op.inputs, op.identity, strict=True):
                if eye:
                    add(v, L)  # L @ I = L exactly
                    continue
                c = L @ w
                add(v, c)
                err += gamma(op.size + 2) * ((absL @ np.abs(w)) * vmax(v)).sum(axis=2)
        elif isinstance(op, Activation):
            r = relax[op.output]
            Lp, Ln = np.maximum(L, 0.0), np.minimum(L, 0.0)
            c = Lp * r.a_lo[:, None, :] + Ln * r.a_up[:, None, :]
            add(op.input, c)
            t = Lp * r.c_lo[:, None, :] + Ln * r.c_up[:, None, :]
            bias += t.sum(axis=2)
            err += gamma(op.size + 3) * ((np.abs(c) * vmax(op.input)).sum(axis=2) + np.abs(t).sum(axis=2))
        elif isinstance(op, Product):
            (lx, _ux), (ly, uy) = conc[op.left], conc[op.right]
            Lp, Ln = np.maximum(L, 0.0), np.minimum(L, 0.0)
            # lower plane  z >= ly x + lx y - lx ly ; upper plane  z <= uy x + lx y - lx uy
            cx = Lp * ly[:, None, :] + Ln * uy[:, None, :]
            cy = L * lx[:, None, :]
            add(op.left, cx)
            add(op.right, cy)
            t = -(Lp * (lx * ly)[:, None, :] + Ln * (lx * uy)[:, None, :])
            bias += t.sum(axis=2)
            err += gamma(op.size + 4) * ((np.abs(cx) * vmax(op.left)).sum(axis=2)
                                         + (np.abs(cy) * vmax(op.right)).sum(axis=2) + 2 * np.abs(t).sum(axis=2))
        else:  # Slice
            full = np.zeros((B, K, net.sizes[op.input]))
            full[:, :, op.start:op.stop] = L
            add(op.input, full)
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
    box = _Box(lo, hi)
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
    relax: dict[str, _Relax] = {}
    B = lo.shape[0]
    for i, op in enumerate(net.ops):
        name = op.output
        needs = name in net.outputs or any(not isinstance(c, Affine | Slice) for c in consumers.get(name, ()))
        if isinstance(op, Affine) and needs and (op.size <= refine_max or name in net.outputs):
            eye = np.broadcast_to(np.eye(op.size), (B, op.size, op.size))
            lower = _backward_lower(net, i + 1, name, eye, conc, relax, box)
            upper = -_backward_lower(net, i + 1, name, -eye, conc, relax, box)
            l0, u0 = conc[name]
            conc[name] = (np.maximum(l0, lower), np.maximum(np.minimum(u0, upper), np.maximum(l0, lower)))
        if isinstance(op, Activation):
            l, u = conc[op.input]
            if op.kind == "relu":
                relax[name] = _relu_relax(l, u)
                conc[name] = (np.maximum(l, 0.0), np.maximum(u, 0.0))
            else:
                relax[name] = _Relax(*_sshape_lines(op.kind, l, u))
                conc[name] = _act_interval(op.kind, l, u)
        elif isinstance(op, Slice):
            l, u = conc[op.input]
            conc[name] = (l[:, op.start:op.stop], u[:, op.start:op.stop])
    return conc


def backsub_bounds(net: Network, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Back-substitution bounds of the first output, (B, m) each."""
    return backsub_values(net, lo, hi)[net.outputs[0]]
