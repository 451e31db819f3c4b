"""Complete decisions of single boxes by mixed-integer linear programming (HiGHS via scipy).

For a ReLU chain (:class:`~aquashield.shield.chain.Chain`, the specification's rows as its
output) and one input box, each clause of the unsafe set ("every row <= 0") is decided by
minimising its largest row over the box, with the exact encoding of every ReLU (Tjeng,
Xiao and Tedrake, ICLR 2019): an unstable neuron ``h = max(z, 0)`` with pre-activation
bounds ``l < 0 < u`` and a binary ``a`` is ``h >= z, h >= 0, h <= z - l (1 - a), h <= u a``;
stable neurons are linear. The bounds (big-M) are the chain's back-substituted ones on the
box, widened by a relative ``BOUND_SLACK``.

Soundness. HiGHS works in floating point with feasibility and optimality tolerances
(primal feasibility 1e-7 by default). A clause is declared to hold only when the solver's
proven lower bound on the objective (its dual bound) exceeds ``margin``, a positive slack
scaled to the rows' magnitudes, which is orders of magnitude larger than the tolerances'
effect on the objective; the big-M bounds are widened for the same reason. A minimiser at
or below zero is a candidate counterexample that is only ever used after the float64
network (and the caller's onnxruntime check) confirms it. What remains is the solver's own
correctness (a bug, or a numerical failure larger than the margin): docs/shield.md states
it, and tests/shield/test_milp.py samples densely inside every box it proves.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from aquashield.shield.chain import Chain, is_relu_chain

BOUND_SLACK = 1e-6
"""Relative widening of every neuron's bounds before they become big-M constants."""
MARGIN = 1e-6
"""The proven minimum of a clause's largest row must exceed this times (1 + the rows'
magnitude bound) for the clause to hold."""


@dataclass(frozen=True)
class MilpResult:
    holds: bool | None
    """True: no point of the box satisfies any clause; False: a candidate counterexample was
    found (``point``); None: undecided within the time limit."""
    point: np.ndarray | None
    seconds: float
    binaries: int
    """Unstable ReLUs encoded with a binary variable."""


def decide_box(chain: Chain, rows: list[slice], lo: np.ndarray, hi: np.ndarray, time_limit_s: float = 10.0,
               pre: list[tuple[np.ndarray, np.ndarray]] | None = None, node_limit: int | None = None) -> MilpResult:
    """Decides one box (lo, hi: (n,)) of a ReLU chain whose outputs are the spec rows;
    ``pre``: the bounds of each ReLU's input on the box (default: the chain's CROWN bounds);
    ``node_limit``: a work limit for each solve beside the time limit."""
    from scipy.optimize import Bounds, LinearConstraint, milp
    from scipy.sparse import coo_array

    if not is_relu_chain(chain):
        raise ValueError("the MILP encoding is exact for ReLU chains only")
    t0 = time.perf_counter()
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if pre is None:
        pre = chain.crown(lo[None], hi[None]).pre
    vals = chain.interval(lo[None], hi[None])
    # variables: x, then one block per step (the value after it), then binaries, then t
    sizes = [chain.n]
    for s in chain.steps:
        sizes.append(s.W.shape[0] if s.affine else sizes[-1])
    offs = np.concatenate([[0], np.cumsum(sizes)])
    n_cont = int(offs[-1])
    var_lo, var_hi = [lo], [hi]
    r_idx, c_idx, v_dat, c_lo, c_hi = [], [], [], [], []
    row = 0
    bin_rows: list[tuple[int, int, float, float, int]] = []  # (h var, z var, l, u, index of its binary)
    pre_iter = iter(pre)
    for k, s in enumerate(chain.steps):
        a, b = int(offs[k]), int(offs[k + 1])  # input block, output block
        d = sizes[k + 1]
        vl, vu = vals[k]
        span = np.maximum(np.abs(vl[0]), np.abs(vu[0]))
        var_lo.append(vl[0] - BOUND_SLACK * (1 + span))
        var_hi.append(vu[0] + BOUND_SLACK * (1 + span))
        if s.affine:
            # out - W in = b
            W = s.W
            nz_r, nz_c = np.nonzero(W)
            for i in range(d):
                r_idx.append(row + i)
                c_idx.append(b + i)
                v_dat.append(1.0)
            r_idx.extend(row + nz_r)
            c_idx.extend(a + nz_c)
            v_dat.extend(-W[nz_r, nz_c])
            c_lo.extend(s.b)
            c_hi.extend(s.b)
            row += d
            continue
        pl, pu = next(pre_iter)
        lb = pl[0] - BOUND_SLACK * (1 + np.abs(pl[0]))
        u = pu[0] + BOUND_SLACK * (1 + np.abs(pu[0]))
        for i in range(d):
            z, h = a + i, b + i
            if lb[i] >= 0:  # active: h = z
                r_idx += [row, row]
                c_idx += [h, z]
                v_dat += [1.0, -1.0]
                c_lo.append(0.0)
                c_hi.append(0.0)
                row += 1
            elif u[i] <= 0:  # dead: h = 0 (its bounds say so)
                var_lo[-1][i], var_hi[-1][i] = 0.0, 0.0
            else:
                bin_rows.append((h, z, float(lb[i]), float(u[i]), len(bin_rows)))
        var_lo[-1] = np.where(lb >= 0, var_lo[-1], np.maximum(var_lo[-1], 0.0))
    n_bin = len(bin_rows)
    t_var = n_cont + n_bin
    for h, z, l_i, u_i, j in bin_rows:
        a_var = n_cont + j
        # h - z >= 0 ; h - z - l a <= -l ; h - u a <= 0   (h >= 0 by its bound)
        r_idx += [row, row]
        c_idx += [h, z]
        v_dat += [1.0, -1.0]
        c_lo.append(0.0)
        c_hi.append(np.inf)
        row += 1
        r_idx += [row, row, row]
        c_idx += [h, z, a_var]
        v_dat += [1.0, -1.0, -l_i]
        c_lo.append(-np.inf)
        c_hi.append(-l_i)
        row += 1
        r_idx += [row, row]
        c_idx += [h, a_var]
        v_dat += [1.0, -u_i]
        c_lo.append(-np.inf)
        c_hi.append(0.0)
        row += 1
    base_rows = row
    out = int(offs[-2])  # the spec rows: the last block
    y_lo, y_hi = vals[-1]
    scale = float(np.max(np.maximum(np.abs(y_lo), np.abs(y_hi)))) if y_lo.size else 1.0
    margin = MARGIN * (1.0 + scale)
    lo_all = np.concatenate([*var_lo, np.zeros(n_bin), [-np.inf]])
    hi_all = np.concatenate([*var_hi, np.ones(n_bin), [np.inf]])
    integrality = np.concatenate([np.zeros(n_cont), np.ones(n_bin), [0]])
    cost = np.zeros(t_var + 1)
    cost[t_var] = 1.0
    for r in rows:
        if time.perf_counter() - t0 > time_limit_s:
            return MilpResult(None, None, time.perf_counter() - t0, n_bin)
        ri, ci, vd, cl, ch = list(r_idx), list(c_idx), list(v_dat), list(c_lo), list(c_hi)
        rr = base_rows
        for k in range(r.start, r.stop):  # t - y_k >= 0
            ri += [rr, rr]
            ci += [t_var, out + k]
            vd += [1.0, -1.0]
            cl.append(0.0)
            ch.append(np.inf)
            rr += 1
        A = coo_array((vd, (ri, ci)), shape=(rr, t_var + 1)).tocsr()
        left = max(0.1, time_limit_s - (time.perf_counter() - t0))
        res = milp(cost, constraints=LinearConstraint(A, cl, ch), integrality=integrality,
                   bounds=Bounds(lo_all, hi_all),
                   options={"time_limit": left, "disp": False, **({"node_limit": node_limit} if node_limit else {})})
        dual = getattr(res, "mip_dual_bound", None)
        if res.x is not None and res.fun <= margin:
            point = np.clip(res.x[:chain.n], lo, hi)
            y = chain.jacobian(point[None])[0][0]
            if (y[r] <= 0.0).all():  # confirmed in float64 (the caller confirms with onnxruntime)
                return MilpResult(False, point, time.perf_counter() - t0, n_bin)
            return MilpResult(None, None, time.perf_counter() - t0, n_bin)
        if res.status == 2:  # infeasible: the encoding has no point at all (bounds too tight to be true)
            return MilpResult(None, None, time.perf_counter() - t0, n_bin)
        if dual is None or not np.isfinite(dual) or dual <= margin:
            return MilpResult(None, None, time.perf_counter() - t0, n_bin)
    return MilpResult(True, None, time.perf_counter() - t0, n_bin)
