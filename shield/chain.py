"""Batched bounds of feed-forward chains: interval arithmetic and CROWN back-substitution
over many boxes in a few large matrix products.

Most policies are chains: affine maps with elementwise activations between them (ReLU,
sigmoid, tanh), the specification's linear map last. :meth:`Chain.of` recognises such a
:class:`~aquashield.shield.network.Network` (None for anything else: recurrent cells,
products, slices go through :mod:`aquashield.shield.bounds`). On a chain, a batch of B
boxes is bounded as follows:

1. interval bounds of every value (Moore), the fallback and the magnitudes that bound
   rounding errors;
2. the pre-activation bounds of every activation by back-substitution (CROWN, Zhang et
   al., NeurIPS 2018): the affine map before it, then each earlier relaxation and affine
   map, down to the input box. The relaxations are the operators' own
   (:meth:`Activation.relax <aquashield.shield.ops.Activation.relax>`), made from the
   tightest bounds known, so ReLU's triangle with the adaptive lower slope and the
   sigmoid's and tanh's chord and tangent lines. A layer's lower and upper bounds are one
   pass (the rows of ``W`` and ``-W``), wide layers in passes of ``neuron_chunk`` rows;
3. the output by the same back-substitution.

Coefficients that do not depend on the box (the affine maps between the output and the
last activation, and the first step from any pre-activation) are multiplied once per
network, not once per box. Per-box coefficient matrices are multiplied as one matrix
product over the whole batch ((B K, d) @ (d, d')).

Floating point. As in :mod:`aquashield.shield.ops`: every product and sum is followed by an
a-priori bound of its rounding error, ``gamma_n * sum |terms|``, added outward. The sum of
magnitudes ``|L| |W| v`` is evaluated as ``|L| (|W| v)``, which is the same number in exact
arithmetic and costs a matrix-vector product instead of a matrix-matrix one. The
interval and CROWN bounds are intersected, so each is only ever tightened.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aquashield.shield.network import Network
from aquashield.shield.ops import U32, Activation, Affine, Relaxation, Relu, down, gamma, up


@dataclass(frozen=True)
class Step:
    """One item of a chain: an affine map ``W v + b`` (``act`` None) or an activation."""

    W: np.ndarray | None = None
    b: np.ndarray | None = None
    act: Activation | None = None

    @property
    def affine(self) -> bool:
        return self.act is None


@dataclass(frozen=True)
class Bounds:
    """Bounds of a chain's output over a batch of boxes, and what the back-substitution found."""

    lower: np.ndarray
    """(B, m) sound lower bounds of each output."""
    upper: np.ndarray
    """(B, m) sound upper bounds of each output."""
    coef: np.ndarray | None
    """(B, m, n) coefficients on the input of each output's lower bound (CROWN), None for
    interval bounds: how much each input moves the bound, the branching heuristic's score."""
    pre: list[tuple[np.ndarray, np.ndarray]]
    """(B, d) bounds of each activation's input, in order."""


DENSE_SHARE = 0.5
"""Where more than this share of a layer's (box, neuron) pairs needs bounding, every neuron
is bounded with rows shared by the boxes (fewer, larger products); below it, only the pairs
asked for, one row each."""


class Chain:
    """A feed-forward network as a list of :class:`Step`."""

    def __init__(self, steps: list[Step], n_inputs: int):
        self.steps, self.n = steps, n_inputs
        self.absW = [None if s.W is None else np.abs(s.W) for s in steps]
        self.absb = [None if s.b is None else np.abs(s.b) for s in steps]

    @classmethod
    def of(cls, net: Network) -> Chain | None:
        """The chain of ``net``, or None when it is not one (several inputs, products,
        slices, affine maps of several values, values read twice)."""
        if len(net.inputs) != 1 or len(net.outputs) != 1:
            return None
        current = net.inputs[0][0]
        steps: list[Step] = []
        for op in net.ops:
            if op.inputs != (current,):
                return None
            if isinstance(op, Affine):
                steps.append(Step(op.weights[0], op.bias))
            elif isinstance(op, Activation):
                steps.append(Step(act=op))
            else:
                return None
            current = op.output
        if current != net.outputs[0] or not steps or not steps[-1].affine:
            return None
        return cls(steps, net.input_size)

    # ------------------------------------------------------------- interval arithmetic
    def _affine_interval(self, i: int, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = self.steps[i]
        mid, rad = 0.5 * (lo + hi), 0.5 * (hi - lo)  # rounding of mid and rad is covered below
        c = mid @ s.W.T + s.b
        r = rad @ self.absW[i].T
        mag = np.maximum(np.abs(lo), np.abs(hi)) @ self.absW[i].T + self.absb[i]
        err = gamma(s.W.shape[1] + 4) * (mag + np.abs(c) + r)
        return down(c - r - err), up(c + r + err)

    def interval(self, lo: np.ndarray, hi: np.ndarray,
                 known: list | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
        """Interval bounds of the value after every step, (B, size) each; with ``known``,
        each activation's input intersected with the bounds known for it (a list in the
        order of :attr:`Bounds.pre`, e.g. a parent box's, valid on every sub-box) before it
        is used."""
        out, k = [], 0
        for i, s in enumerate(self.steps):
            lo, hi = self._affine_interval(i, lo, hi) if s.affine else s.act.interval([lo], [hi])
            if known is not None and i + 1 < len(self.steps) and not self.steps[i + 1].affine:
                kl, ku = known[k]  # the input of an activation
                lo = np.maximum(lo, kl)
                hi = np.maximum(np.minimum(hi, ku), lo)
                k += 1
            out.append((lo, hi))
        return out

    # ----------------------------------------------------------- back-substitution
    def _backward(self, upto: int, L: np.ndarray, bias: np.ndarray, err: np.ndarray, lo: np.ndarray,
                  hi: np.ndarray, vals: list, relax: dict[int, Relaxation], keep_coef: bool = False):
        """Lower bound of ``L v + bias`` where ``v`` is the input of step ``upto`` (the value
        after step ``upto - 1``), L (K, d) shared by the boxes or (B, K, d), substituting
        steps ``upto - 1 .. 0`` back to the boxes (B, n). Returns (B, K) lower bounds and,
        with ``keep_coef``, the (B, K, n) coefficients on the input."""
        B = lo.shape[0]
        # per-box coefficients are kept as (K, B, d): matrix products over the batch need no transposes
        i = upto - 1
        while i >= 0:
            s = self.steps[i]
            if s.affine:
                vin = self._vmax(i, lo, hi, vals)
                absL = np.abs(L)
                if L.ndim == 2:  # shared: one product for every box
                    bias = bias + L @ s.b
                    err = err + gamma(s.W.shape[0] + 2) * (absL @ self.absb[i] + (vin @ (absL @ self.absW[i]).T))
                    L = L @ s.W
                else:
                    K, Bk, d = L.shape
                    bias = bias + (L @ s.b).T
                    wv = vin @ self.absW[i].T  # (B, d): |W| max|v| per box
                    err = err + gamma(d + 2) * ((absL @ self.absb[i]).T + np.einsum("kbd,bd->bk", absL, wv))
                    L = (L.reshape(K * Bk, d) @ s.W).reshape(K, Bk, s.W.shape[1])
                i -= 1
                continue
            r = relax[i]
            monotone = bool((r.a_lo >= 0).all() and (r.a_up >= 0).all())
            prev = self.steps[i - 1] if i > 0 else None
            if monotone and L.ndim == 2 and prev is not None and prev.affine and prev.W.shape[1] < 2 * L.shape[0]:
                # fused when its (d, B, n_in) products are smaller than the (K, B, d) coefficients
                L, bias, err = self._fused(i, L, bias, err, r, lo, hi, vals)
                i -= 2
                continue
            vin = self._vmax(i, lo, hi, vals)
            if L.ndim == 2:
                L = np.broadcast_to(L[:, None, :], (L.shape[0], B, L.shape[1]))
            Lp, Ln = np.maximum(L, 0.0), np.minimum(L, 0.0)
            coef = Lp * r.a_lo
            coef += Ln * r.a_up
            t = np.einsum("kbd,bd->bk", Lp, r.c_lo) + np.einsum("kbd,bd->bk", Ln, r.c_up)
            d = coef.shape[2]
            cmag = np.abs(r.c_lo) + np.abs(r.c_up)
            if monotone:  # |coef| = L+ a_lo - L- a_up and |L| = L+ - L-: no absolute-value passes
                err = err + gamma(d + 3) * (np.einsum("kbd,bd->bk", Lp, r.a_lo * vin + cmag)
                                            - np.einsum("kbd,bd->bk", Ln, r.a_up * vin + cmag))
            else:
                err = err + gamma(d + 3) * (np.einsum("kbd,bd->bk", np.abs(coef), vin)
                                            + np.einsum("kbd,bd->bk", np.abs(L), cmag))
            bias = bias + t
            L = coef
            i -= 1
        # concretize over the boxes
        if L.ndim == 2:
            L = np.broadcast_to(L[:, None, :], (L.shape[0], B, L.shape[1]))
        mid, rad = 0.5 * (lo + hi), 0.5 * (hi - lo)
        absL = np.abs(L)
        val = np.einsum("kbn,bn->bk", L, mid) - np.einsum("kbn,bn->bk", absL, rad) + bias
        xm = np.maximum(np.abs(lo), np.abs(hi))
        err = err + gamma(self.n + 4) * (np.einsum("kbn,bn->bk", absL, xm) + np.abs(bias) + np.abs(val))
        return down(val - err), (L.transpose(1, 0, 2) if keep_coef else None)

    def _layer_dense(self, j: int, neuron_chunk: int, lo: np.ndarray, hi: np.ndarray, vals: list,
                     relax: dict[int, Relaxation]) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of every neuron of affine step ``j`` by back-substitution, the
        rows shared by the boxes, ``neuron_chunk`` rows a pass: (B, d) each."""
        W, b = self.steps[j].W, self.steps[j].b
        B = lo.shape[0]
        lows, ups = [], []
        half = max(1, neuron_chunk // 2)
        for a in range(0, W.shape[0], half):
            Wc, bc = W[a:a + half], b[a:a + half]
            K = Wc.shape[0]
            both = np.concatenate([bc, -bc])  # lower bounds of z and of -z in one pass
            e0 = gamma(2) * np.broadcast_to(np.abs(both), (B, 2 * K))
            lw, _ = self._backward(j, np.concatenate([Wc, -Wc]), np.broadcast_to(both, (B, 2 * K)), e0, lo, hi,
                                   vals, relax)
            lows.append(lw[:, :K])
            ups.append(-lw[:, K:])
        return np.concatenate(lows, axis=1), np.concatenate(ups, axis=1)

    def _backward_rows(self, upto: int, L: np.ndarray, box: np.ndarray, bias: np.ndarray, err: np.ndarray,
                       lo: np.ndarray, hi: np.ndarray, vals: list, relax: dict[int, Relaxation]) -> np.ndarray:
        """Lower bounds of ``L[p] v + bias[p]`` over box ``box[p]``, where ``v`` is the input of
        step ``upto``: as :meth:`_backward`, one row per (box, bound) pair (P, d), so that
        only the pairs asked for are bounded. Returns (P,)."""
        i = upto - 1
        while i >= 0:
            s = self.steps[i]
            if s.affine:
                # (P, d): |W| max|v| of each row's box
                wv = np.take(self._vmax(i, lo, hi, vals) @ self.absW[i].T, box, axis=0)
                absL = np.abs(L)
                bias = bias + L @ s.b
                err = err + gamma(s.W.shape[0] + 2) * (absL @ self.absb[i] + np.einsum("pd,pd->p", absL, wv))
                L = L @ s.W
                i -= 1
                continue
            r = relax[i]
            vin = np.take(self._vmax(i, lo, hi, vals), box, axis=0)
            Lp, Ln = np.maximum(L, 0.0), np.minimum(L, 0.0)
            c_lo, c_up = np.take(r.c_lo, box, axis=0), np.take(r.c_up, box, axis=0)
            coef = Lp * np.take(r.a_lo, box, axis=0)
            coef += Ln * np.take(r.a_up, box, axis=0)
            bias = bias + np.einsum("pd,pd->p", Lp, c_lo) + np.einsum("pd,pd->p", Ln, c_up)
            err = err + gamma(L.shape[1] + 3) * (np.einsum("pd,pd->p", np.abs(coef), vin)
                                                 + np.einsum("pd,pd->p", np.abs(L), np.abs(c_lo) + np.abs(c_up)))
            L = coef
            i -= 1
        mid, rad = (0.5 * (lo + hi))[box], (0.5 * (hi - lo))[box]
        absL = np.abs(L)
        val = np.einsum("pn,pn->p", L, mid) - np.einsum("pn,pn->p", absL, rad) + bias
        xm = np.maximum(np.abs(lo), np.abs(hi))[box]
        err = err + gamma(self.n + 4) * (np.einsum("pn,pn->p", absL, xm) + np.abs(bias) + np.abs(val))
        return down(val - err)

    def _vmax(self, i: int, lo: np.ndarray, hi: np.ndarray, vals: list) -> np.ndarray:
        """max |v| of the input of step i, (B, d)."""
        a, b = vals[i - 1] if i else (lo, hi)
        return np.maximum(np.abs(a), np.abs(b))

    def _fused(self, i: int, L: np.ndarray, bias: np.ndarray, err: np.ndarray, r: Relaxation, lo: np.ndarray,
               hi: np.ndarray, vals: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Activation step i and affine step i - 1 at once, for coefficients L (K, d) shared
        by the boxes: ``(L+ diag(a_lo) + L- diag(a_up)) W = L+ (a_lo W) + L- (a_up W)``, one
        matrix product over the batch each, without the (B, K, d) coefficient matrices. The
        slopes of a monotone activation are nonnegative, so ``|coefficients|`` splits the
        same way for the rounding bounds."""
        W, b = self.steps[i - 1].W, self.steps[i - 1].b
        B = lo.shape[0]
        K, d = L.shape
        n_in = W.shape[1]
        Lp, Ln = np.maximum(L, 0.0), np.minimum(L, 0.0)
        a_lo, a_up = r.a_lo, r.a_up  # (B, d), >= 0: the caller checked
        vin_act = self._vmax(i, lo, hi, vals)  # (B, d)
        vin_aff = self._vmax(i - 1, lo, hi, vals)  # (B, n_in)
        wv = vin_aff @ self.absW[i - 1].T  # (B, d)
        Aneg = np.abs(Ln)

        def both(x_lo: np.ndarray, x_up: np.ndarray) -> np.ndarray:  # L+ x_lo + L- x_up, (B, d) -> (B, K)
            return (x_lo @ Lp.T) + (x_up @ Ln.T)

        def mags(x_lo: np.ndarray, x_up: np.ndarray) -> np.ndarray:  # |L+| x_lo + |L-| x_up
            return (x_lo @ Lp.T) + (x_up @ Aneg.T)

        bias = bias + both(r.c_lo, r.c_up) + both(a_lo * b, a_up * b)
        err = err + gamma(d + 3) * (mags(a_lo * vin_act, a_up * vin_act) + np.abs(r.c_lo) @ Lp.T
                                    + np.abs(r.c_up) @ Aneg.T)
        err = err + gamma(d + 2) * (mags(a_lo * np.abs(b), a_up * np.abs(b)) + mags(a_lo * wv, a_up * wv))
        # (K, d) @ (d, B n_in) twice: the new coefficients of every box
        Wlo = (a_lo.T[:, :, None] * W[:, None, :]).reshape(d, B * n_in)
        Wup = (a_up.T[:, :, None] * W[:, None, :]).reshape(d, B * n_in)
        newL = (Lp @ Wlo + Ln @ Wup).reshape(K, B, n_in)
        return newL, bias, err

    def crown(self, lo: np.ndarray, hi: np.ndarray, neuron_chunk: int = 64, intermediate: str = "crown",
              known: list | None = None) -> Bounds:
        """CROWN bounds of the output over boxes (B, n); see the module docstring. With
        ``intermediate="interval"`` the activations' input bounds are the interval ones
        (CROWN-IBP: one back-substitution, from the output, instead of one per layer), with
        ``"symbolic"`` those of :meth:`forward_symbolic` (one forward pass of linear bounds,
        cheap when the inputs are few). ``known``: bounds of the activations' inputs valid on
        these boxes (:meth:`interval`); only the neurons they and the interval bounds leave
        unstable are bounded again."""
        if intermediate not in ("crown", "interval", "symbolic"):
            raise ValueError(f"intermediate={intermediate!r}: 'crown', 'symbolic' or 'interval'")
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        B = lo.shape[0]
        vals = self.forward_symbolic(lo, hi) if intermediate == "symbolic" else self.interval(lo, hi, known)
        relax: dict[int, Relaxation] = {}
        pre = []
        refreshed = len(self.steps)  # the values from here on are stale after a tightening
        for i, s in enumerate(self.steps):
            if s.affine:
                continue
            j = i - 1  # the value bounded: the input of the activation, the output of step j
            if intermediate == "crown" and j > 0 and self.steps[j].affine and not self._first_affine(j):
                l0, u0 = vals[j]
                W, b = self.steps[j].W, self.steps[j].b
                # only the neurons that the bounds so far leave unstable: a stable neuron's
                # relaxation is exact (ReLU) or nearly (sigmoid, tanh), whatever its bounds
                want = ((l0 < 0.0) & (u0 > 0.0)) if isinstance(s.act, Relu) else (u0 >= l0)
                if want.mean() > DENSE_SHARE:  # most of them: every neuron, the rows shared by the boxes
                    lw, uw = self._layer_dense(j, neuron_chunk, lo, hi, vals, relax)
                    nl, nu = np.maximum(l0, lw), np.minimum(u0, uw)
                else:
                    nl, nu = l0.copy(), u0.copy()
                    bi, ni = np.nonzero(want)
                    step = max(1, neuron_chunk * 64)
                    for a in range(0, len(bi), step):
                        pb, pn = bi[a:a + step], ni[a:a + step]
                        both = np.concatenate([b[pn], -b[pn]])  # lower bounds of z and of -z in one pass
                        lw = self._backward_rows(j, np.concatenate([W[pn], -W[pn]]), np.concatenate([pb, pb]),
                                                 both, gamma(2) * np.abs(both), lo, hi, vals, relax)
                        P = len(pb)
                        nl[pb, pn] = np.maximum(l0[pb, pn], lw[:P])
                        nu[pb, pn] = np.minimum(u0[pb, pn], -lw[P:])
                vals[j] = (nl, np.maximum(nu, nl))
                vals[i] = s.act.interval([vals[j][0]], [vals[j][1]])
                # up to the next activation's input: the only values the next layer reads
                nxt = next((k for k in range(i + 1, len(self.steps)) if not self.steps[k].affine), len(self.steps))
                self._refresh(i + 1, vals, nxt)
                refreshed = nxt
            pre.append(vals[j])
            relax[i] = s.act.relax([vals[j][0]], [vals[j][1]])
        if refreshed < len(self.steps):
            self._refresh(refreshed, vals)
        # the output: back-substitution from after the last step
        last = len(self.steps)
        m = self.steps[-1].W.shape[0]
        eye = np.eye(m)
        zero = np.zeros((B, m))
        low, coef = self._backward(last, eye, zero, zero, lo, hi, vals, relax, keep_coef=True)
        nup, _ = self._backward(last, -eye, zero, zero, lo, hi, vals, relax)
        l0, u0 = vals[-1]
        lower = np.maximum(l0, low)
        upper = np.maximum(np.minimum(u0, -nup), lower)
        return Bounds(lower, upper, coef, pre)

    def forward_symbolic(self, lo: np.ndarray, hi: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Bounds of the value after every step, (B, size) each: linear lower and upper
        bounds in the input carried forward (symbolic intervals, as ReluVal and DeepPoly's
        forward pass), each value's concrete bounds the tighter of theirs and the interval
        ones. Coefficients are held as centre and radius, ``(A_l + A_u) / 2`` and
        ``(A_u - A_l) / 2``, so that an affine map is two products, ``W C`` and ``|W| R``,
        over the whole batch at once ((size, d) @ (d, B n)). Every rounding error is folded
        into the constants through a majorant of the coefficients shared by the boxes
        (``|W_k| ... |W_1|``; the activations' slopes are in [0, 1]); activations whose
        slopes are not fall back to interval bounds from there on."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        B, n = lo.shape
        vals = self.interval(lo, hi)
        mid, rad = 0.5 * (lo + hi), 0.5 * (hi - lo)
        xm = (np.abs(mid) + rad).T  # (n, B), >= max |x| up to the rounding of mid and rad
        xm = up(xm * (1.0 + gamma(4)))
        C = np.broadcast_to(np.eye(n)[:, None, :], (n, B, n))  # (d, B, n)
        R = np.zeros((n, B, n))
        cl = np.zeros((n, B))
        cu = np.zeros((n, B))
        M = np.eye(n)  # majorant of |A_l| and |A_u|, (d, n)
        for i, s in enumerate(self.steps):
            d = C.shape[0]
            if s.affine:
                d2 = s.W.shape[0]
                cm, cr = 0.5 * (cl + cu), 0.5 * (cu - cl)
                Cn = (s.W @ C.reshape(d, B * n)).reshape(d2, B, n)
                Rn = (self.absW[i] @ R.reshape(d, B * n)).reshape(d2, B, n)
                bm = s.W @ cm + s.b[:, None]
                br = self.absW[i] @ cr
                Mn = up((self.absW[i] @ M) * (1.0 + gamma(d + 4)))
                # the products' rounding, in the coefficients (over max |x|) and in the constants
                e = gamma(d + 6) * (Mn @ xm + self.absW[i] @ (np.abs(cl) + np.abs(cu)) + self.absb[i][:, None])
                C, R, M = Cn, Rn, Mn
                cl, cu = down(bm - br - e), up(bm + br + e)
            else:
                zl, zu = vals[i - 1]
                r = s.act.relax([zl], [zu])
                if not _unit_slopes(r):
                    return vals  # the later values keep their interval bounds
                a_lo, a_up = r.a_lo.T[:, :, None], r.a_up.T[:, :, None]  # (d, B, 1)
                Al, Au = a_lo * (C - R), a_up * (C + R)
                C, R = 0.5 * (Al + Au), 0.5 * (Au - Al)
                e = gamma(8) * (M @ xm + np.abs(cl) + np.abs(cu) + np.abs(r.c_lo.T) + np.abs(r.c_up.T))
                cl = down(r.a_lo.T * cl + r.c_lo.T - e)
                cu = up(r.a_up.T * cu + r.c_up.T + e)
                M = up(M * (1.0 + gamma(8)))
            # concrete bounds: min and max of the linear bounds over each box
            Al_mid = np.einsum("dbn,bn->db", C, mid)
            span = np.einsum("dbn,bn->db", np.abs(C - R), rad), np.einsum("dbn,bn->db", np.abs(C + R), rad)
            rmid = np.einsum("dbn,bn->db", R, mid)
            e = gamma(n + 6) * (M @ xm + np.abs(cl) + np.abs(cu))
            sl = down(Al_mid - rmid - span[0] + cl - e).T
            su = up(Al_mid + rmid + span[1] + cu + e).T
            ol, ou = vals[i]
            nl = np.maximum(ol, sl)
            vals[i] = (nl, np.maximum(np.minimum(ou, su), nl))
            if i + 1 < len(self.steps):  # the next step's interval bounds from these; it tightens its own in turn
                self._refresh(i + 1, vals, i + 2)
        return vals

    def crown_ibp(self, lo: np.ndarray, hi: np.ndarray, chunk: int = 256, known: list | None = None) -> Bounds:
        """CROWN-IBP bounds of the output over boxes (B, n) with the back-substitution's
        per-box products in single precision: the fast first stage of the verifier.

        The relaxations are made in double precision from the interval bounds, as in
        :meth:`crown`; the coefficients are then carried in float32 and every float32
        result is treated as exact, the difference from the exact product of what was
        held being bounded and subtracted: for an activation, ``|G - fl(G)| <= 16 u |L|
        max|z|`` (slopes rounded to float32, a product and a sum per element; every
        activation here has slopes in [0, 1], so ``|G| <= |L|``); for an affine map,
        ``(gamma_d + 2u) |L| |W| max|v|``; the constants likewise. ``|L|`` is bounded by a
        majorant shared by every box (``|C| |W_k| ... |W_j|``, in double precision rounded
        up), so each error term is one (B, d) @ (d, K) product instead of per-box absolute
        values. The boxes are processed ``chunk`` at a time, so that the (K, chunk, d)
        coefficients stay in cache. Falls back to :meth:`crown` for activations whose
        slopes leave [0, 1]."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        B = lo.shape[0]
        vals = self.interval(lo, hi, known)
        relax: dict[int, Relaxation] = {}
        pre = []
        for i, s in enumerate(self.steps):
            if not s.affine:
                pre.append(vals[i - 1])
                r = relax[i] = s.act.relax([vals[i - 1][0]], [vals[i - 1][1]])
                if not _unit_slopes(r):
                    return self.crown(lo, hi, intermediate="interval")
        # the affine steps after the last activation: one shared map (K, d) and bias, in float64
        m = self.steps[-1].W.shape[0]
        L = np.concatenate([np.eye(m), -np.eye(m)])
        K = L.shape[0]
        bias = np.zeros((B, K))
        err = np.zeros((B, K))
        i = len(self.steps) - 1
        while i >= 0 and self.steps[i].affine:
            s = self.steps[i]
            vin = self._vmax(i, lo, hi, vals)
            absL = np.abs(L)
            bias = bias + L @ s.b
            err = err + gamma(s.W.shape[0] + 2) * (absL @ self.absb[i] + vin @ (absL @ self.absW[i]).T)
            L = L @ s.W
            i -= 1
        if i < 0:  # no activation: the map is exact up to the rounding bounded above
            return self.crown(lo, hi, intermediate="interval")
        L32 = L.astype(np.float32)
        # the rounding of L to float32, over the values it multiplies
        err = err + self._vmax(i + 1, lo, hi, vals) @ np.abs(L - L32.astype(np.float64)).T
        M0 = np.abs(L32).astype(np.float64)
        lower_part, coef = np.empty((B, K)), np.empty((B, m, self.n))
        for a in range(0, B, chunk):
            sl = slice(a, min(B, a + chunk))
            bsum, e, c = self._backward32(i, L32, M0, lo[sl], hi[sl], [(v[0][sl], v[1][sl]) for v in vals],
                                          {k: Relaxation(r.a_lo[sl], r.c_lo[sl], r.a_up[sl], r.c_up[sl])
                                           for k, r in relax.items()})
            lower_part[sl] = bsum - e
            coef[sl] = c[:m].transpose(1, 0, 2)
        total = bias + lower_part
        total = down(total - err - gamma(8) * (np.abs(bias) + np.abs(lower_part)))
        l0, u0 = vals[-1]
        lower = np.maximum(l0, total[:, :m])
        upper = np.maximum(np.minimum(u0, -total[:, m:]), lower)
        return Bounds(lower, upper, coef, pre)

    def _backward32(self, last: int, L: np.ndarray, M: np.ndarray, lo: np.ndarray, hi: np.ndarray, vals: list,
                    relax: dict[int, Relaxation]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The float32 back-substitution of :meth:`crown_ibp` from step ``last`` (an
        activation) down to the boxes: (B, K) value before rounding bounds, (B, K) bound of
        its rounding errors, (K, B, n) coefficients on the input."""
        u = U32
        B = lo.shape[0]
        K = L.shape[0]
        bias = np.zeros((K, B))
        err = np.zeros((B, K))
        Lb = None  # (K, B, d) per-box coefficients, float32
        for i in range(last, -1, -1):
            s = self.steps[i]
            vin = self._vmax(i, lo, hi, vals)
            if s.affine:
                d = s.W.shape[0]
                if i == 0:  # the first map (to the few inputs) in double precision: its errors dominate
                    Lb = Lb.astype(np.float64)
                    bias += Lb @ s.b
                    err += gamma(d + 2) * (vin @ (M @ self.absW[i]).T + (M @ self.absb[i])[None, :])
                    Lb = (Lb.reshape(K * B, d) @ s.W).reshape(K, B, s.W.shape[1])
                    M = up((M @ self.absW[i]) * (1.0 + gamma(d + 2)))
                    continue
                g = gamma(d + 2, U32) + 2 * u
                bias += Lb @ s.b.astype(np.float32)
                Mn = up((M @ self.absW[i]) * (1.0 + g))
                err += g * (vin @ Mn.T + (M @ self.absb[i])[None, :])
                Lb = (Lb.reshape(K * B, d) @ s.W.astype(np.float32)).reshape(K, B, s.W.shape[1])
                M = Mn
                continue
            r = relax[i]
            a_up, delta = r.a_up.astype(np.float32), (r.a_lo - r.a_up).astype(np.float32)
            src = L[:, None, :] if Lb is None else Lb
            Lp = np.maximum(src, np.float32(0.0))
            G = src * a_up
            G += Lp * delta
            c_lo, c_up = r.c_lo.astype(np.float32), r.c_up.astype(np.float32)
            # L+ c_lo + L- c_up = L c_up + L+ (c_lo - c_up)
            if Lb is None:
                t = (c_up @ L.T + (c_lo - c_up) @ Lp[:, 0, :].T).T
            else:
                t = np.einsum("kbd,bd->kb", src, c_up) + np.einsum("kbd,bd->kb", Lp, c_lo - c_up)
            bias += t
            d = r.a_up.shape[1]
            cmag = np.abs(r.c_lo) + 2.0 * np.abs(r.c_up)  # |c_up| + |c_lo - c_up| <= this
            # slopes 0 and 1 (stable ReLUs) are exact in float32, and so are their products
            inexact = ~(((r.a_lo == 0.0) | (r.a_lo == 1.0)) & ((r.a_up == 0.0) | (r.a_up == 1.0)))
            err += 16 * u * ((vin * inexact) @ M.T) + (gamma(d + 4, U32) + 4 * u) * (cmag @ M.T)
            M = up(M * (1.0 + 16 * u))
            Lb = G
        mid, rad = 0.5 * (lo + hi), 0.5 * (hi - lo)
        val = np.einsum("kbn,bn->kb", Lb, mid) - np.einsum("kbn,bn->kb", np.abs(Lb), rad)
        n = lo.shape[1]
        err += gamma(n + 4) * ((np.abs(mid) + rad) @ M.T)
        total = (bias + val).T
        err += gamma(4) * (np.abs(bias) + np.abs(val)).T
        return total, err, Lb

    def _first_affine(self, j: int) -> bool:
        """Whether step j is preceded by affine steps only (its interval bound is already the
        best a linear bound can give: exact up to rounding)."""
        return all(s.affine for s in self.steps[:j])

    def _refresh(self, start: int, vals: list, stop: int | None = None) -> None:
        """Interval bounds of the steps from ``start`` on (to ``stop``, excluded), after a
        tightening before them, intersected with what was known."""
        for i in range(start, len(self.steps) if stop is None else stop):
            s = self.steps[i]
            lo, hi = vals[i - 1]
            nl, nu = self._affine_interval(i, lo, hi) if s.affine else s.act.interval([lo], [hi])
            ol, ou = vals[i]
            low = np.maximum(ol, nl)
            vals[i] = (low, np.maximum(np.minimum(ou, nu), low))

    def interval_bounds(self, lo: np.ndarray, hi: np.ndarray) -> Bounds:
        """Interval bounds of the output over boxes (B, n)."""
        vals = self.interval(np.asarray(lo, np.float64), np.asarray(hi, np.float64))
        pre = [vals[i - 1] for i, s in enumerate(self.steps) if not s.affine]
        return Bounds(vals[-1][0], vals[-1][1], None, pre)


    # --------------------------------------------------------------- points
    def jacobian(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Outputs (B, m) and their Jacobians (B, m, n) at points x (B, n) in float64 (a
        ReLU's derivative at 0 taken as 0): the counterexample search's gradients."""
        v = np.asarray(x, np.float64)
        slopes = []
        for s in self.steps:
            if s.affine:
                v = v @ s.W.T + s.b
            else:
                if isinstance(s.act, Relu):
                    slopes.append((v > 0).astype(np.float64))
                else:
                    slopes.append(s.act.df(v))
                v = s.act.evaluate([v])
        m = self.steps[-1].W.shape[0]
        P = v.shape[0]
        J = np.tile(np.eye(m), (P, 1))  # (P m, m): each point's rows stacked, one matrix product a step
        k = len(slopes)
        for s in reversed(self.steps):
            if s.affine:
                J = J @ s.W
            else:
                k -= 1
                J = (J.reshape(P, m, -1) * slopes[k][:, None, :]).reshape(P * m, -1)
        J = J.reshape(P, m, -1)
        return v, J


def _unit_slopes(r: Relaxation) -> bool:
    """Whether every slope of a relaxation lies in [0, 1] (a relaxation step then never grows
    a coefficient, which the shared majorants of the rounding bounds rely on)."""
    return all(((a >= 0.0) & (a <= 1.0)).all() for a in (r.a_lo, r.a_up))


def is_relu_chain(chain: Chain) -> bool:
    """Whether every activation of the chain is a ReLU (piecewise linear: exact MILP encodings exist)."""
    return all(s.affine or isinstance(s.act, Relu) for s in chain.steps)
