"""Independent sub-boxes: bisection, decision, counterexample search, violation metric.

Each input box is bisected into sub-boxes that are decided on their own: *holds* (no
point of it is a counterexample), *violated* (every point is) or *unknown* (split it
again, down to ``max_depth`` or until the time budget is spent). Boxes are processed in
batches; a batch is a pure function of (network, spec, method, boxes), so batches can run
in worker processes here, or on other machines later, and be merged in any order.

The bisection tree is kept (node arrays) and becomes the shield index.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Executor
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import numpy as np

from aquashield.core.backend import LOCAL, Backend
from aquashield.core.index import Label
from aquashield.shield.bounds import backsub_values, interval_bounds
from aquashield.shield.chain import Chain, is_relu_chain
from aquashield.shield.milp import decide_box
from aquashield.shield.network import Network
from aquashield.shield.spec import Spec


class Method(IntEnum):
    INTERVAL = 0
    SYMBOLIC = 1


class Outcome(IntEnum):
    """Result of one property (and the CLI's exit code minus 10)."""

    HOLDS = 0
    VIOLATED = 1
    UNKNOWN = 2


# ----------------------------------------------------------------- one batch
@dataclass
class BatchResult:
    labels: np.ndarray
    """(B,) Label per box (HOLDS, VIOLATED or UNKNOWN)."""
    split_dims: np.ndarray
    """(B,) dimension to bisect for unknown boxes."""
    counterexample: np.ndarray | None
    """A float64 point (in some box) whose output satisfies the unsafe condition, if found."""
    deciders: np.ndarray | None = None
    """(B,) index into :data:`DECIDERS` of the bound that decided each box (0 for unknown ones)."""
    pre: list[tuple[np.ndarray, np.ndarray]] | None = None
    """Bounds of each activation's input on each box, (B, d) pairs in order (chains only):
    valid on its sub-boxes too, where they are passed back as ``known``."""


DECIDERS = ("interval", "crown-ibp", "crown", "sweep", "milp")
"""What decides a box: interval bounds, CROWN-IBP, CROWN, the generic operator sweep, MILP."""


_SPEC_NETS: dict[tuple[int, int], tuple] = {}


def _spec_net(net: Network, spec: Spec) -> tuple[Network, list[slice], Chain | None]:
    """The network with the specification's rows as its output, each clause's rows, and its
    chain form (None when it is not a chain); cached per (network, spec) pair."""
    key = (id(net), id(spec))
    hit = _SPEC_NETS.get(key)
    if hit is None or hit[0] is not net or hit[1] is not spec:
        C, d, rows = spec.stacked()
        snet = net.with_output_map(C, d)
        if len(_SPEC_NETS) >= 16:
            _SPEC_NETS.clear()
        hit = _SPEC_NETS[key] = (net, spec, snet, rows, Chain.of(snet))
    return hit[2], hit[3], hit[4]


def _labels(gl: np.ndarray, gu: np.ndarray, rows: list[slice]) -> tuple[np.ndarray, np.ndarray]:
    """Labels from bounds of the spec rows (B, K), and the row of the clause closest to being
    refuted in each box (its row with the largest lower bound, in the clause whose best row
    is lowest): holds where every clause has a row certainly > 0, violated where some clause
    has every row certainly <= 0."""
    B = gl.shape[0]
    holds = np.ones(B, bool)
    violated = np.zeros(B, bool)
    best_row = np.zeros(B, np.intp)
    best_gap = np.full(B, np.inf)
    for r in rows:
        holds &= (gl[:, r] > 0.0).any(axis=1)
        violated |= (gu[:, r] <= 0.0).all(axis=1)
        k = r.start + gl[:, r].argmax(axis=1)
        gap = gl[np.arange(B), k]
        better = gap < best_gap
        best_row = np.where(better, k, best_row)
        best_gap = np.where(better, gap, best_gap)
    labels = np.where(holds, Label.HOLDS, np.where(violated, Label.VIOLATED, Label.UNKNOWN)).astype(np.uint8)
    return labels, best_row


def decide_batch(net: Network, spec: Spec, method: Method, lo: np.ndarray, hi: np.ndarray,
                 search: bool = True, known: list[tuple[np.ndarray, np.ndarray]] | None = None) -> BatchResult:
    """Decides a batch of boxes (B, n); pure, picklable inputs and outputs.

    Interval bounds first; with the symbolic method, the boxes they leave undecided are
    bounded by back-substitution: on feed-forward chains CROWN-IBP (its per-box products in
    single precision, :meth:`Chain.crown_ibp <aquashield.shield.chain.Chain.crown_ibp>`), then on the boxes still
    undecided full CROWN (:meth:`Chain.crown <aquashield.shield.chain.Chain.crown>`), on other
    networks the operator sweep (:func:`~aquashield.shield.bounds.backsub_values`).

    ``known``: bounds of a chain's activation inputs valid on these boxes (those of the boxes
    they were split from, :attr:`BatchResult.pre`); the bounds start from them, so that the
    neurons they prove stable are not bounded again."""
    snet, rows, chain = _spec_net(net, spec)
    lo, hi = np.atleast_2d(np.asarray(lo, np.float64)), np.atleast_2d(np.asarray(hi, np.float64))
    B, n = lo.shape
    pre = None
    if chain is not None:
        vals = chain.interval(lo, hi, known)
        gl, gu = vals[-1]
        pre = [vals[i - 1] for i, s in enumerate(chain.steps) if not s.affine]
    else:
        gl, gu = interval_bounds(snet, lo, hi)
    labels, best_row = _labels(gl, gu, rows)
    deciders = np.zeros(B, np.uint8)
    coef = milp_cex = None
    if method is Method.SYMBOLIC and (labels == Label.UNKNOWN).any():
        coef = np.zeros((B, n))
        # cheaper bounds first: each stage bounds only the boxes the previous ones left undecided
        stages = (("interval", "crown-ibp"), ("crown", "crown")) if chain is not None else ((None, "sweep"),)
        for intermediate, decider in stages:
            idx = np.flatnonzero(labels == Label.UNKNOWN)
            if not len(idx):
                break
            if chain is not None:
                kn = [(pl[idx], pu[idx]) for pl, pu in pre]
                b = (chain.crown_ibp(lo[idx], hi[idx], known=kn) if intermediate == "interval"
                     else chain.crown(lo[idx], hi[idx], intermediate=intermediate, known=kn))
                for (pl, pu), (bl, bu) in zip(pre, b.pre, strict=True):
                    pl[idx], pu[idx] = bl, bu
                sl, su, A = b.lower, b.upper, b.coef  # A: (b, K, n)
            else:
                fwd: dict = {}
                sl, su = backsub_values(snet, lo[idx], hi[idx], forward_out=fwd)[snet.outputs[0]]
                A = fwd[snet.outputs[0]].Al.transpose(0, 2, 1)  # (b, n, K) -> (b, K, n)
            gl[idx], gu[idx] = np.maximum(gl[idx], sl), np.minimum(gu[idx], su)
            labels, best_row = _labels(gl, gu, rows)
            coef[idx] = A[np.arange(len(idx)), best_row[idx]]
            deciders[idx[labels[idx] != Label.UNKNOWN]] = DECIDERS.index(decider)
        if chain is not None and is_relu_chain(chain) and (labels == Label.UNKNOWN).any():
            before = labels
            labels, milp_cex = _complete(chain, rows, lo, hi, labels, b, idx)
            deciders[(before == Label.UNKNOWN) & (labels != Label.UNKNOWN)] = DECIDERS.index("milp")
    unknown = labels == Label.UNKNOWN
    width = hi - lo
    split = np.zeros(B, np.intp)
    cex = milp_cex
    if unknown.any():
        idx = np.flatnonzero(unknown)
        # Smear: |derivative of the clause's guiding row in x_j| times the width of x_j; on a
        # chain the exact gradient at the box's centre (it ranks the inputs better than the
        # bound's own coefficients, which the relaxations of unstable neurons distort)
        if chain is not None:
            _, J = chain.jacobian(0.5 * (lo[idx] + hi[idx]))
            c = J[np.arange(len(idx)), best_row[idx]]
        else:
            c = coef[idx] if coef is not None else _finite_gradient(snet, lo[idx], hi[idx], best_row[idx])
        score = np.abs(c) * width[idx]
        score = np.where(width[idx] > 0, score + 1e-300 * width[idx], -1.0)
        split[idx] = score.argmax(axis=1)
        if search and cex is None:
            cex = _search(snet, rows, lo[idx], hi[idx], c)
            if cex is None and chain is not None:
                # the most promising boxes first: the lowest upper bound of a clause's largest row
                promise = np.min([gu[idx][:, r].max(axis=1) for r in rows], axis=0)
                pick = idx[np.argsort(promise)[:ATTACK_BOXES]]
                cex = _attack(chain, rows, lo[pick], hi[pick])
    return BatchResult(labels, split, cex, deciders, pre)


def _finite_gradient(snet: Network, lo: np.ndarray, hi: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Gradient of output ``row`` at each box centre by central differences (B, n)."""
    B, n = lo.shape
    c = 0.5 * (lo + hi)
    h = np.maximum(1e-4 * (hi - lo), 1e-9)
    pts = np.repeat(c[:, None, :], 2 * n, axis=1)
    eye = np.eye(n)
    pts[:, :n] += eye * h[:, None, :]
    pts[:, n:] -= eye * h[:, None, :]
    g = snet.evaluate(pts.reshape(-1, n)).reshape(B, 2 * n, -1)[np.arange(B), :, row]
    return (g[:, :n] - g[:, n:]) / (2 * h)


def _search(snet: Network, rows: list[slice], lo: np.ndarray, hi: np.ndarray, coef: np.ndarray) -> np.ndarray | None:
    """Candidate points: centres, the vertex that minimises the guiding row, a few
    projected-gradient steps from the centre and random points; returns one that is a
    counterexample in float64, if any."""
    rng = np.random.default_rng(0)
    B, n = lo.shape
    cands = [0.5 * (lo + hi), np.where(coef > 0, lo, hi)]
    x = cands[0].copy()
    step = 0.25 * (hi - lo)
    for _ in range(3):
        x = np.clip(x - step * np.sign(coef), lo, hi)
        cands.append(x.copy())
        step *= 0.5
    cands.append(lo + (hi - lo) * rng.random((B, n)))
    pts = np.concatenate(cands)
    g = snet.evaluate(pts)
    for r in rows:
        hit = (g[:, r] <= 0.0).all(axis=1)
        if hit.any():
            return pts[np.flatnonzero(hit)[0]].copy()
    return None


MILP_MAX_BINARIES = 12
"""Undecided boxes with at most this many unstable ReLUs are decided by MILP
(:mod:`aquashield.shield.milp`) instead of being split further."""
MILP_NODES = 5000
"""Branch-and-bound nodes one such MILP may use: a work limit, so that what it decides does
not depend on the machine's speed (the result of a verification is a function of its inputs)."""
MILP_TIME_S = 5.0
"""Time limit of one such MILP, a safety net behind the node limit."""



def _complete(chain: Chain, rows: list[slice], lo: np.ndarray, hi: np.ndarray, labels: np.ndarray, bounds,
              idx: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Decides the undecided boxes whose CROWN bounds (``bounds``, computed for the boxes
    ``idx``) leave few unstable ReLUs, by MILP; returns the labels and a candidate
    counterexample (confirmed in float64) if one was found."""
    unstable = sum(((pl < 0) & (pu > 0)).sum(axis=1) for pl, pu in bounds.pre)  # (len(idx),)
    labels = labels.copy()
    cex = None
    # a criterion of the box alone: which boxes a MILP decides does not depend on the batching
    for k in np.flatnonzero(unstable <= MILP_MAX_BINARIES):
        i = idx[k]
        if labels[i] != Label.UNKNOWN:
            continue
        pre = [(pl[k:k + 1], pu[k:k + 1]) for pl, pu in bounds.pre]
        r = decide_box(chain, rows, lo[i], hi[i], MILP_TIME_S, pre=pre, node_limit=MILP_NODES)
        if r.holds:
            labels[i] = Label.HOLDS
        elif r.holds is False and cex is None:
            cex = r.point
    return labels, cex


ATTACK_BOXES = 64
"""Undecided boxes per batch that the projected-gradient attack searches."""


def _attack(chain: Chain, rows: list[slice], lo: np.ndarray, hi: np.ndarray, starts: int = 4,
            steps: int = 12) -> np.ndarray | None:
    """Projected gradient descent (signed steps, halving) on the clause nearest to holding
    at each point, its largest row, from the centre and random points of each box; a point
    where every row of some clause is <= 0 is returned."""
    rng = np.random.default_rng(1)
    B, n = lo.shape
    width = hi - lo
    x = np.concatenate([0.5 * (lo + hi)] + [lo + width * rng.random((B, n)) for _ in range(starts - 1)])
    blo, bhi, w = np.tile(lo, (starts, 1)), np.tile(hi, (starts, 1)), np.tile(width, (starts, 1))
    step = 0.25 * w
    for _ in range(steps + 1):
        y, J = chain.jacobian(x)
        worst = np.stack([y[:, r].max(axis=1) for r in rows], axis=1)  # (P, clauses): <= 0 is a counterexample
        if (worst <= 0.0).any():
            return x[np.flatnonzero((worst <= 0.0).any(axis=1))[0]].copy()
        top = np.stack([r.start + y[:, r].argmax(axis=1) for r in rows], axis=1)  # each clause's largest row
        row = top[np.arange(len(x)), worst.argmin(axis=1)]
        g = J[np.arange(len(x)), row]
        x = np.clip(x - step * np.sign(g), blo, bhi)
        step *= 0.6
    return None


# ---------------------------------------------------------------- the search
@dataclass
class Tree:
    """Bisection forest: node arrays; roots are the first ``n_roots`` nodes."""

    lo: list[np.ndarray]
    hi: list[np.ndarray]
    n_roots: int
    dim: list[int] = field(default_factory=list)
    value: list[float] = field(default_factory=list)
    left: list[int] = field(default_factory=list)
    label: list[int] = field(default_factory=list)
    depth: list[int] = field(default_factory=list)
    decider: list[int] = field(default_factory=list)
    """Per node, the index into :data:`DECIDERS` of what decided it (0 for undecided nodes)."""

    def leaves(self):
        """Yields (node, lo, hi, Label) for every leaf, by descending from the roots."""
        for root in range(self.n_roots):
            stack = [(root, self.lo[root], self.hi[root])]
            while stack:
                node, lo, hi = stack.pop()
                left = self.left[node]
                if left < 0:
                    yield node, lo, hi, Label(self.label[node])
                    continue
                d, v = self.dim[node], self.value[node]
                lhi, rlo = hi.copy(), lo.copy()
                lhi[d], rlo[d] = v, v
                stack.append((left, lo, lhi))
                stack.append((left + 1, rlo, hi))

    def add(self, depth: int) -> int:
        self.dim.append(-1)
        self.value.append(0.0)
        self.left.append(-1)
        self.label.append(int(Label.UNKNOWN))
        self.depth.append(depth)
        self.decider.append(0)
        return len(self.label) - 1


@dataclass(frozen=True)
class Estimate:
    value: float
    """Estimated violated share of the input box."""
    ci_low: float
    ci_high: float
    """Confidence interval of ``value`` (the formal bounds clip it)."""
    confidence: float
    samples: int
    """Points drawn in the unknown leaves (0 when nothing was unknown)."""
    hits: int
    """How many of them violate the property."""

    def as_json(self) -> dict:
        return {"value": self.value, "ci": [self.ci_low, self.ci_high], "confidence": self.confidence,
                "samples": self.samples, "violating_samples": self.hits}


@dataclass
class Result:
    spec: str
    outcome: Outcome
    violation_lower: float
    violation_upper: float
    counterexample: list[float] | None
    boxes: dict[str, int]
    seconds: float
    method: str
    tree: Tree
    timed_out: bool
    estimate: Estimate | None = None
    """Sampled violation inside the unknown leaves (:mod:`aquashield.shield.estimate`), when asked for."""
    decided_by: dict[str, int] = field(default_factory=dict)
    """Decided leaves by what decided them (:data:`DECIDERS`)."""


def _volume(lo: np.ndarray, hi: np.ndarray) -> float:
    w = hi - lo
    return float(np.prod(w[w > 0])) if (w > 0).any() else 1.0


def verify(net: Network, spec: Spec, method: Method = Method.SYMBOLIC, timeout_s: float = 60.0,
           max_depth: int = 60, batch: int = 512, workers: int = 1, stop_at_counterexample: bool = True,
           confirm=None, progress=None, backend: Backend = LOCAL) -> Result:
    """Decides ``spec`` on ``net``; see the module docstring.

    ``confirm(x) -> bool`` re-checks a float64 counterexample on the real model (e.g. with
    onnxruntime); an unconfirmed candidate is ignored. ``progress(decided_fraction)`` is
    called after each batch. ``backend`` runs the batches when ``workers > 1`` (local
    processes or Ray tasks); the batches and their order do not depend on it, so neither
    does the result.
    """
    t0 = time.perf_counter()
    tree = Tree([b[0] for b in spec.boxes], [b[1] for b in spec.boxes], len(spec.boxes))
    # (node, lo, hi, bounds of its activations' inputs from the box it was split from, or None)
    frontier: list[tuple[int, np.ndarray, np.ndarray, list | None]] = []
    for lo, hi in spec.boxes:
        frontier.append((tree.add(0), lo.astype(np.float64), hi.astype(np.float64), None))
    vols = [_volume(lo, hi) for lo, hi in spec.boxes]
    total = sum(vols)
    root_of: dict[int, int] = {i: i for i in range(len(spec.boxes))}
    decided_vol = {Label.HOLDS: 0.0, Label.VIOLATED: 0.0}
    cex: np.ndarray | None = None
    timed_out = False
    pool: Executor | None = None
    if workers > 1:
        pool = backend.executor(workers, _worker_init, (net, spec))
    try:
        while frontier:
            if time.perf_counter() - t0 > timeout_s:
                timed_out = True
                break
            chunks = []
            per_chunk = max(1, min(batch, math.ceil(len(frontier) / max(workers, 1))))
            for _ in range(max(workers, 1)):
                if not frontier:
                    break
                take, frontier = frontier[:per_chunk], frontier[per_chunk:]
                chunks.append(take)
            if pool is not None:
                futures = [pool.submit(_worker_decide, int(method), np.stack([c[1] for c in ch]),
                                       np.stack([c[2] for c in ch]), _known(ch)) for ch in chunks]
                results = [f.result() for f in futures]
            else:
                results = [decide_batch(net, spec, method, np.stack([c[1] for c in ch]), np.stack([c[2] for c in ch]),
                                        known=_known(ch)) for ch in chunks]
            for ch, res in zip(chunks, results, strict=True):
                if res.counterexample is not None and cex is None and (confirm is None or confirm(res.counterexample)):
                    cex = res.counterexample
                deciders = res.deciders if res.deciders is not None else np.zeros(len(ch), np.uint8)
                for k, ((node, lo, hi, _), lab, dim, how) in enumerate(zip(ch, res.labels, res.split_dims, deciders,
                                                                            strict=True)):
                    frac = 0.5 ** tree.depth[node] * vols[root_of[node]] / total
                    if lab != Label.UNKNOWN:
                        tree.label[node] = int(lab)
                        tree.decider[node] = int(how)
                        decided_vol[Label(lab)] += frac
                        continue
                    if tree.depth[node] >= max_depth or hi[dim] <= lo[dim]:
                        continue  # stays an unknown leaf
                    mid = 0.5 * (lo[dim] + hi[dim])
                    if not lo[dim] < mid < hi[dim]:
                        continue  # cannot bisect further in floating point
                    left = tree.add(tree.depth[node] + 1)
                    right = tree.add(tree.depth[node] + 1)
                    root_of[left] = root_of[right] = root_of[node]
                    tree.dim[node], tree.value[node], tree.left[node] = int(dim), float(mid), left
                    tree.label[node] = int(Label.SPLIT)
                    lhi, rlo = hi.copy(), lo.copy()
                    lhi[dim], rlo[dim] = mid, mid
                    kn = None if res.pre is None else [(pl[k], pu[k]) for pl, pu in res.pre]
                    frontier.append((left, lo, lhi, kn))
                    frontier.append((right, rlo, hi, kn))
            if progress is not None:
                progress(decided_vol[Label.HOLDS] + decided_vol[Label.VIOLATED])
            if cex is not None and stop_at_counterexample:
                break
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    counts = {"holds": 0, "violated": 0, "unknown": 0}
    for lab in tree.label:
        if lab != Label.SPLIT:
            counts[Label(lab).name.lower()] += 1
    decided_by: dict[str, int] = {}
    for lab, how in zip(tree.label, tree.decider, strict=True):
        if lab in (Label.HOLDS, Label.VIOLATED):
            decided_by[DECIDERS[how]] = decided_by.get(DECIDERS[how], 0) + 1
    v_lo = decided_vol[Label.VIOLATED]
    v_hi = 1.0 - decided_vol[Label.HOLDS]
    if cex is not None:
        outcome = Outcome.VIOLATED
    elif counts["unknown"] == 0 and counts["violated"] == 0 and not frontier:
        outcome = Outcome.HOLDS
    elif counts["violated"] > 0:
        outcome = Outcome.VIOLATED  # a whole box is unsafe: any of its points is a counterexample
        vnode = tree.label.index(int(Label.VIOLATED))
        cex = _node_centre(tree, vnode)
    else:
        outcome = Outcome.UNKNOWN
    return Result(spec.name, outcome, v_lo, max(v_hi, v_lo), None if cex is None else [float(v) for v in cex],
                  counts, time.perf_counter() - t0, method.name.lower(), tree, timed_out, decided_by=decided_by)


def _node_centre(tree: Tree, node: int) -> np.ndarray:
    """Centre of a leaf's box."""
    for k, lo, hi, _ in tree.leaves():
        if k == node:
            return 0.5 * (lo + hi)
    raise ValueError(f"node {node} is not a leaf of the tree")


# ------------------------------------------------------------------ workers
_W: dict = {}


def _worker_init(net: Network, spec: Spec) -> None:
    _W["net"], _W["spec"] = net, spec


def _worker_decide(method: int, lo: np.ndarray, hi: np.ndarray, known: list | None = None) -> BatchResult:
    return decide_batch(_W["net"], _W["spec"], Method(method), lo, hi, known=known)


def _known(chunk: list) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """The stacked bounds that a chunk's boxes inherit, when every box has them."""
    if not chunk or any(c[3] is None for c in chunk):
        return None
    return [(np.stack([c[3][k][0] for c in chunk]), np.stack([c[3][k][1] for c in chunk]))
            for k in range(len(chunk[0][3]))]


def ort_confirmer(model_path: str | Path, spec: Spec, input_names: list[tuple[str, int]]):
    """``confirm(x)``: runs the ONNX model with onnxruntime on ``x`` and checks the unsafe set.

    The session is created at the first call, so that worker processes are forked before
    onnxruntime starts any thread."""
    state: dict = {}

    def confirm(x: np.ndarray) -> bool:
        if not state:
            import onnxruntime as ort

            opts = ort.SessionOptions()
            opts.intra_op_num_threads = 1
            state["sess"] = ort.InferenceSession(str(model_path), opts, providers=["CPUExecutionProvider"])
            state["meta"] = {i.name: i for i in state["sess"].get_inputs()}
        sess, meta = state["sess"], state["meta"]
        feeds, start = {}, 0
        for name, n in input_names:
            shape = [d if isinstance(d, int) and d > 0 else 1 for d in meta[name].shape]
            feeds[name] = np.asarray(x[start:start + n], np.float32).reshape(shape)
            start += n
        y = np.asarray(sess.run(None, feeds)[0], np.float64).reshape(1, -1)
        return bool(spec.is_counterexample(y)[0])

    return confirm
